"""The two modes of monocular sequence inference (``mmsf infer``).

* ``stream`` (online): every frame is encoded once and costs one time step, the triplet ending at it;
  the per-level recurrent states run on from triplet to triplet over the whole sequence (optionally
  dropped every N time steps). After frame i arrives, frame i-1 (the triplet's centre) gets its result,
  so every frame but the first and the last gets one.
* ``window``: the 5-frame clips of the evaluation protocol, stride 1, as in the released DAVIS / nuScenes
  scripts: every clip starts from a fresh state, only its last triplet is kept, and the result is named
  after the clip's frame index 3 (the centre of the last triplet) — after frame i arrives, frame i-1 gets
  its result too, but the first three frames and the last get none. It is the network call ``evaluate``
  makes for KITTI's frames 07..11.

Both modes flip-post-process alike: the same mode runs on the mirrored frames (mirrored intrinsics) and
the two results are blended as Monodepth does (``mmsf.models.postprocess``).
"""

from __future__ import annotations

import torch

from mmsf import geometry
from mmsf.evaluation.evaluator import run_model
from mmsf.inference.sources import WINDOW
from mmsf.models.postprocess import blend_flipped


class StreamPredictor:
    """``--mode stream``: one encoder pass and one time step per frame (``MultiFrameSceneFlow.stream_step``).

    ``reset_every`` N > 0 drops the recurrent states before every N-th time step (0: never).
    """

    def __init__(self, model, k_net: torch.Tensor, *, width: int, flip_pp: bool, reset_every: int) -> None:
        if not hasattr(model, "stream_step"):
            raise ValueError(f"--mode stream needs a multi-frame model, not {type(model).__name__}; "
                             f"use --mode window")
        if reset_every < 0:
            raise ValueError(f"--reset-every must be >= 0, got {reset_every}")
        self.model, self.k, self.flip_pp, self.reset_every = model, k_net, flip_pp, reset_every
        # mirrored column u -> W-1-u maps cx to W-1-cx, as flip_postprocess does
        self.k_flip = geometry.flip_intrinsics(k_net, width - 1)
        self.state = self.state_flip = None

    def push(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``frame (1, 3, h, w)`` -> (disparity (1, 1, h, w), forward scene flow (1, 3, h, w)) of the
        previous frame, or None for the first two frames."""
        steps = 0 if self.state is None else self.state.steps
        reset = self.reset_every > 0 and steps > 0 and steps % self.reset_every == 0
        out, self.state = self.model.stream_step(frame, self.k, self.state, reset=reset)
        if self.flip_pp:
            flipped, self.state_flip = self.model.stream_step(geometry.flip_image(frame), self.k_flip,
                                                              self.state_flip, reset=reset)
        if out is None:
            return None
        disp, sf = out.disparity[0][:, 0], out.sceneflow_forward[0][:, 0]
        if self.flip_pp:
            disp = blend_flipped(disp, geometry.flip_image(flipped.disparity[0][:, 0]))
            sf = blend_flipped(sf, geometry.flip_sceneflow(flipped.sceneflow_forward[0][:, 0]))
        return disp, sf


class WindowPredictor:
    """``--mode window``: the last triplet of the 5-frame clip ending at each new frame (fresh state)."""

    def __init__(self, model, k_net: torch.Tensor, *, flip_pp: bool) -> None:
        self.model, self.k, self.flip_pp = model, k_net, flip_pp
        self.buffer: list[torch.Tensor] = []

    def push(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        self.buffer = [*self.buffer[-(WINDOW - 1):], frame]
        if len(self.buffer) < WINDOW:
            return None
        out = run_model(self.model, torch.stack(self.buffer, dim=1), self.k, flip_pp=self.flip_pp)
        return out.disparity[0][:, -1], out.sceneflow_forward[0][:, -1]


def make_predictor(mode: str, model, k_net: torch.Tensor, *, width: int, flip_pp: bool, reset_every: int):
    if mode == "stream":
        return StreamPredictor(model, k_net, width=width, flip_pp=flip_pp, reset_every=reset_every)
    if mode == "window":
        return WindowPredictor(model, k_net, flip_pp=flip_pp)
    raise ValueError(f"unknown mode {mode!r} (stream | window)")
