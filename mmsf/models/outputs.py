"""The network's output container (the model contract in COMMON.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass
class SceneFlowOutput:
    """Per-scale lists, **finest first** (scale 0 at the input resolution, then 1/2, 1/4, 1/8).

    * ``disparity[s]``: ``(B, S, 1, Hs, Ws)``, a fraction of the image width (sigmoid x 0.3, in 0..0.3);
    * ``sceneflow_forward[s]``, ``sceneflow_backward[s]``: ``(B, S, 3, Hs, Ws)`` in metres, camera frame.

    Multi-frame presets: S = T - 2 time steps, one per triplet (t-1, t, t+1); all maps belong to the centre
    frame t; forward is t -> t+1, backward t -> t-1.

    ``baseline_2frame``: S = T - 1 frame pairs (t, t+1); ``disparity`` is frame t's, ``sceneflow_forward``
    is t -> t+1, ``sceneflow_backward`` is t+1 -> t (on frame t+1's pixels) and ``disparity_next`` holds
    frame t+1's disparity (from the backward pass). ``disparity_next`` is None for the other presets.
    """

    disparity: list[torch.Tensor]
    sceneflow_forward: list[torch.Tensor]
    sceneflow_backward: list[torch.Tensor]
    disparity_next: list[torch.Tensor] | None = None

    @property
    def num_scales(self) -> int:
        return len(self.disparity)

    def map(
        self,
        disparity_fn: Callable[[torch.Tensor], torch.Tensor],
        sceneflow_fn: Callable[[torch.Tensor], torch.Tensor],
    ) -> SceneFlowOutput:
        """A new output with ``disparity_fn`` applied to every disparity, ``sceneflow_fn`` to every flow."""
        nxt = None if self.disparity_next is None else [disparity_fn(d) for d in self.disparity_next]
        return SceneFlowOutput(
            disparity=[disparity_fn(d) for d in self.disparity],
            sceneflow_forward=[sceneflow_fn(s) for s in self.sceneflow_forward],
            sceneflow_backward=[sceneflow_fn(s) for s in self.sceneflow_backward],
            disparity_next=nxt,
        )

    def zip_map(
        self,
        other: SceneFlowOutput,
        disparity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        sceneflow_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    ) -> SceneFlowOutput:
        """Combine two outputs of the same layout element-wise."""
        nxt = None
        if self.disparity_next is not None and other.disparity_next is not None:
            nxt = [disparity_fn(a, b) for a, b in zip(self.disparity_next, other.disparity_next)]
        return SceneFlowOutput(
            disparity=[disparity_fn(a, b) for a, b in zip(self.disparity, other.disparity)],
            sceneflow_forward=[sceneflow_fn(a, b) for a, b in zip(self.sceneflow_forward,
                                                                   other.sceneflow_forward)],
            sceneflow_backward=[sceneflow_fn(a, b) for a, b in zip(self.sceneflow_backward,
                                                                    other.sceneflow_backward)],
            disparity_next=nxt,
        )
