"""Multi-Mono-SF networks (paper §3, Fig. 2 and 4; released models/model_monosceneflow.py, MonoSceneFlow).

``MultiFrameSceneFlow`` runs overlapping triplets (t-1, t, t+1) of a clip in order. Per triplet and pyramid
level (coarse to fine) it backward-warps the features of t+1 and t-1 with the upsampled forward/backward
scene flow, correlates both with frame t, and decodes both directions with the level's shared decoder;
the two disparity logits are averaged. A ConvLSTM at the finer levels carries states across triplets.
``TwoFrameSceneFlow`` is the paper's advanced two-frame baseline (Table 3/5, first row).

Directions are batched along the batch axis wherever they are independent (warping, normalization,
correlation, decoding): identical results, half the kernel launches.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmsf import geometry
from mmsf.models.correlation import cost_volume, normalize_features
from mmsf.models.decoder import SceneFlowDecoder
from mmsf.models.encoder import FeaturePyramidEncoder
from mmsf.models.layers import LEAKY_SLOPE, resize_as
from mmsf.models.outputs import SceneFlowOutput
from mmsf.models.warping import sceneflow_to_optical_flow, warp_by_sceneflow
from mmsf.ops import cpu_kernels
from mmsf.ops.layout import memory_format_of
from mmsf.ops.precision import at_least_float32

MIN_SIZE = 32  # the 1/32 level must keep at least one pixel


@dataclass
class _LevelState:
    hidden: torch.Tensor  # (2B, C, h, w): forward direction first, then backward
    cell: torch.Tensor  # (2B, C, h, w), same order


@dataclass
class _StepState:
    levels: list[_LevelState | None]
    sceneflow: torch.Tensor  # previous centre's forward scene flow at network resolution (B, 3, H, W)
    disparity: torch.Tensor  # previous centre's disparity at network resolution (B, 1, H, W)


@dataclass
class FrameFeatures:
    """One frame's encoder output as the time steps use it (``MultiFrameSceneFlow.encode_frames``)."""

    features: list[torch.Tensor]  # per decoding level (coarsest first): (B, C, h, w)
    normalized: list[torch.Tensor]  # the same after normalize_features
    intrinsics: torch.Tensor  # (B, 3, 3) at the input resolution, at least float32
    ks: list[torch.Tensor]  # intrinsics per decoding level
    out_sizes: list[tuple[int, int]]  # output sizes, finest first


@dataclass
class StreamState:
    """What ``MultiFrameSceneFlow.stream_step`` carries from frame to frame."""

    frames: list[FrameFeatures]  # the last <= 3 frames
    recurrent: _StepState | None  # states after the last time step (None: fresh start)
    steps: int = 0  # time steps run so far


def _network_call(method):
    """Run a network method in ``cpu_kernels.network_mode`` of the module's training flag (not while
    ``torch.compile`` traces it)."""
    @functools.wraps(method)
    def call(self, *args, **kwargs):
        if cpu_kernels.compiling():
            return method(self, *args, **kwargs)
        with cpu_kernels.network_mode(training=self.training):
            return method(self, *args, **kwargs)

    return call


def _cat(*xs: torch.Tensor) -> torch.Tensor:
    return torch.cat(xs, dim=0)


def _pair_channels(pieces: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Decoder input ``(2B, sum C, h, w)``: rows ``:B`` hold the channel-concatenated first elements
    (forward direction), rows ``B:`` the second ones (backward).

    In the first piece's dtype (under autocast the float32 estimates would otherwise promote the whole
    input to float32) and memory format. Written into one preallocated buffer: no direction-stacked copy
    of each piece is materialised first (autograd records the slice copies).
    """
    first = pieces[0][0]
    b, (h, w) = first.shape[0], first.shape[-2:]
    total = sum(f.shape[1] for f, _ in pieces)
    out = torch.empty(2 * b, total, h, w, dtype=first.dtype, device=first.device,
                      memory_format=memory_format_of(first))
    start = 0
    for forward, backward in pieces:
        stop = start + forward.shape[1]
        out[:b, start:stop] = forward
        out[b:, start:stop] = backward
        start = stop
    return out


class _SceneFlowBase(nn.Module):
    min_frames = 3

    def __init__(
        self,
        *,
        encoder: FeaturePyramidEncoder,
        decoders: nn.ModuleList,
        upconvs: nn.ModuleList,
        max_displacement: int = 4,
        disparity_scale: float = 0.3,
        baseline: float = geometry.KITTI_BASELINE,
        released_flip_intrinsics: bool = False,
        disparity_normalization: bool = False,
        disparity_normalization_mode: str = "layer",
    ) -> None:
        super().__init__()
        if disparity_normalization_mode not in ("layer", "mean"):
            raise ValueError(f"disparity_normalization_mode must be 'layer' or 'mean', got "
                             f"{disparity_normalization_mode!r}")
        if len(upconvs) != len(decoders) - 1:
            raise ValueError(f"need one upconv per level transition: {len(decoders)} decoders, "
                             f"{len(upconvs)} upconvs")
        if len(decoders) >= len(encoder.channels):
            raise ValueError(f"{len(decoders)} decoding levels need a deeper encoder than {encoder.channels}")
        self.encoder = encoder
        self.decoders = decoders
        self.upconvs = upconvs
        self.max_displacement = max_displacement
        self.disparity_scale = disparity_scale
        self.baseline = baseline
        # Read by ``postprocess.flipped_forward``: the principal point of a mirrored image (cx' = W - cx as
        # released in augmentations.py / the flip intrinsics, else the exact W - 1 - cx).
        self.released_flip_intrinsics = released_flip_intrinsics
        # Training in the wild (supplementary "Self-Supervised Learning in the Wild"; released
        # ``--calculate_disparity_scale``): the disparity logit is layer-normalised over (C, H, W) per sample
        # before the sigmoid, so the output is on a fixed, normalised scale (``mmsf.wild``).
        self.disparity_normalization = disparity_normalization
        self.disparity_normalization_mode = disparity_normalization_mode
        if disparity_normalization:
            # Per decoding level (coarsest first) the fixed (std, mean) the normalised logit is given:
            # (1, 0) is the released layer norm; ``mmsf.wild.logit_calibration.set_normalization`` sets it
            # to the initialising model's logit statistics, so that a model initialised from one trained
            # without the normalisation starts from what that model predicts (docs/deviations.md).
            affine = torch.tensor([[1.0, 0.0]]).repeat(len(decoders), 1)
            self.register_buffer("disparity_logit_affine", affine)
            self._register_load_state_dict_pre_hook(_identity_affine_if_missing, with_module=True)

    def _check_inputs(self, frames: torch.Tensor, intrinsics: torch.Tensor) -> None:
        if not isinstance(frames, torch.Tensor) or frames.ndim != 5 or frames.shape[2] != 3:
            shape = tuple(frames.shape) if isinstance(frames, torch.Tensor) else type(frames).__name__
            raise ValueError(f"frames must be (B, T, 3, H, W), got {shape}")
        b, t, _, h, w = frames.shape
        if t < self.min_frames:
            raise ValueError(f"{type(self).__name__} needs T >= {self.min_frames} frames, "
                             f"got {tuple(frames.shape)}")
        if h < MIN_SIZE or w < MIN_SIZE:
            raise ValueError(f"frames must be at least {MIN_SIZE}x{MIN_SIZE}, got {tuple(frames.shape)}")
        if not frames.is_floating_point():
            raise ValueError(f"frames must be floating point in [0, 1], got dtype {frames.dtype}")
        if not isinstance(intrinsics, torch.Tensor) or tuple(intrinsics.shape) != (b, 3, 3):
            is_tensor = isinstance(intrinsics, torch.Tensor)
            got = tuple(intrinsics.shape) if is_tensor else type(intrinsics).__name__
            raise ValueError(f"intrinsics must be (B, 3, 3) = ({b}, 3, 3) for frames {tuple(frames.shape)}, "
                             f"got {got}")

    def _encode(self, frames: torch.Tensor, intrinsics: torch.Tensor):
        """Encode every frame once. Returns per decoding level (coarsest first) the features
        ``(B, T, C, h, w)``, their normalized version (``normalize_features``, per frame) and intrinsics at
        that level, and the output sizes (finest first)."""
        b, t, _, h, w = frames.shape
        pyramid = self.encoder(frames.reshape(b * t, *frames.shape[2:]))
        num_levels = len(self.decoders)
        feats = [f.reshape(b, t, *f.shape[1:]) for f in pyramid[:num_levels]]
        # Released intrinsics scaling per level: fx, cx by w_l / W and fy, cy by h_l / H (released
        # utils/sceneflow_util.py, intrinsic_scale).
        k = at_least_float32(intrinsics)
        ks = [geometry.scale_intrinsics(k, f.shape[-1] / w, f.shape[-2] / h) for f in feats]
        # Each level's output is upsampled x4 to the size of the pyramid level two steps finer (released
        # MonoSceneFlow.run_multi).
        finer = [tuple(f.shape[-2:]) for f in pyramid[::-1]]
        out_sizes = [(h, w), *finer[: num_levels - 1]]
        # The normalization is per sample, so each frame's normalized features are computed once here
        # rather than again in every triplet/pair that uses the frame.
        normalized = [n.reshape(b, t, *n.shape[1:])
                      for n in normalize_features([f for f in pyramid[:num_levels]])]
        return feats, normalized, ks, out_sizes

    def _upsample(self, per_level: list[torch.Tensor], out_sizes) -> list[torch.Tensor]:
        """Per-level maps (coarsest first) -> finest-first list at the output sizes."""
        return [resize_as(x, size) for x, size in zip(per_level[::-1], out_sizes)]

    def _correlate(self, feat1: torch.Tensor, feat2: torch.Tensor) -> torch.Tensor:
        kernel = self.max_displacement == cpu_kernels.RADIUS
        if kernel and cpu_kernels.usable(feat1, feat2, dtypes=cpu_kernels.FEATURE_DTYPES):
            return cpu_kernels.cost_volume_leaky(feat1, feat2, LEAKY_SLOPE)  # CPU inference, float32
        # In place on the fresh volume (LeakyReLU's backward works from its result).
        volume = cost_volume(feat1, feat2, max_displacement=self.max_displacement)
        return F.leaky_relu(volume, LEAKY_SLOPE, inplace=True)

    def _level_setup(self, lvl: int, *, reference_n, targets, targets_n, coarser, k: torch.Tensor,
                     shared_disparity: bool):
        """The per-level set-up of both decoders (released MonoSceneFlow.run_multi): the coarser level's
        estimates resized to this level (its decoder features through the upconv), the target features of
        both directions backward-warped by them and normalized, and the cost volume against the references.

        ``reference_n``, ``targets``, ``targets_n``: (forward, backward) pairs of ``(B, C, h, w)`` features
        (the references normalized; the targets raw and normalized); ``coarser``: the previous level's
        (sf ``(2B, 3, ...)``, disparity, decoder features), ignored at level 0; ``k``: the intrinsics at
        this level; ``shared_disparity``: one disparity ``(B, 1, ...)`` for both directions (the
        multi-frame reference frame's) instead of one per direction ``(2B, 1, ...)``.
        Returns (cost volume ``(2B, D, h, w)``, (sf, disparity, features) at this level or Nones at 0).
        """
        if lvl == 0:
            warped_n = _cat(*targets_n)  # nothing to warp: the frames' own normalized features
            return self._correlate(_cat(*reference_n), warped_n), (None, None, None)
        sf, disp, feat = coarser
        size = tuple(reference_n[0].shape[-2:])
        sf, disp = resize_as(sf, size), resize_as(disp, size)
        feat = resize_as(self.upconvs[lvl - 1](feat), size)
        warped = warp_by_sceneflow(_cat(*targets), sf, _cat(disp, disp) if shared_disparity else disp,
                                   _cat(k, k), baseline=self.baseline)
        (warped_n,) = normalize_features([warped])
        return self._correlate(_cat(*reference_n), warped_n), (sf, disp, feat)

    def _disparity(self, logit: torch.Tensor, lvl: int) -> torch.Tensor:
        logit = at_least_float32(logit).contiguous()
        if self.disparity_normalization:
            # released run_multi: nn.LayerNorm(dp_1.size()[1:], elementwise_affine=False) (eps 1e-5)
            std, mean = self.disparity_logit_affine[lvl]
            if self.disparity_normalization_mode == "layer":
                logit = F.layer_norm(logit, logit.shape[1:]) * std + mean
            else:  # "mean": only the per-image mean is replaced (the std entry is not used)
                logit = logit - logit.mean(dim=tuple(range(1, logit.ndim)), keepdim=True) + mean
        return torch.sigmoid(logit) * self.disparity_scale


def _identity_affine_if_missing(module: _SceneFlowBase, state_dict, prefix, *_args) -> None:
    """Weights of a model without ``disparity_logit_affine`` (trained without the normalisation, or with
    the released layer norm) load into a normalised one with the identity (1, 0) of every level."""
    identity = torch.tensor([[1.0, 0.0]]).repeat(len(module.decoders), 1)
    state_dict.setdefault(prefix + "disparity_logit_affine", identity)


def _stack(steps: list[list[torch.Tensor]]) -> list[torch.Tensor]:
    """time-major list of finest-first lists -> finest-first list of (B, S, C, H, W)."""
    return [torch.stack(scale, dim=1) for scale in zip(*steps)]


class MultiFrameSceneFlow(_SceneFlowBase):
    """Three-frame estimation with (optional) recurrence over triplets.

    ``shared_cell_state=True`` reproduces the released quirk (MonoSceneFlowDecoder_LSTM.cell_state): one cell
    state per level shared by both directions, so the forward call of step t uses the backward cell of t-1 and
    the backward call uses the forward cell just produced. Decoders with ``recurrent=False`` make triplets
    independent.
    """

    def __init__(self, *, shared_cell_state: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        self.shared_cell_state = shared_cell_state
        self.recurrent = any(d.recurrent for d in self.decoders)
        if self.recurrent and self.decoders[0].recurrent:
            raise ValueError("the coarsest level has no upsampled flow and is never recurrent "
                             "(released MonoSceneFlow.run_multi)")

    @_network_call
    def forward(self, frames: torch.Tensor, intrinsics: torch.Tensor) -> SceneFlowOutput:
        """``frames (B, T, 3, H, W)`` in [0, 1], ``intrinsics (B, 3, 3)`` at (H, W) -> T-2 steps."""
        self._check_inputs(frames, intrinsics)
        state = None
        steps_f, steps_b, steps_d = [], [], []
        for frame in self.encode_frames(frames, intrinsics):
            step, state = self._advance(frame, state)
            if step is not None:
                steps_f.append(step[0])
                steps_b.append(step[1])
                steps_d.append(step[2])
        return SceneFlowOutput(disparity=_stack(steps_d), sceneflow_forward=_stack(steps_f),
                               sceneflow_backward=_stack(steps_b))

    @_network_call
    def encode_frames(self, frames: torch.Tensor, intrinsics: torch.Tensor) -> list[FrameFeatures]:
        """One batched encoder pass over ``frames (B, T, 3, H, W)`` -> the T frames' features."""
        feats, normalized, ks, out_sizes = self._encode(frames, intrinsics)
        k_full = at_least_float32(intrinsics)
        return [FrameFeatures(features=[f[:, t] for f in feats], normalized=[n[:, t] for n in normalized],
                              intrinsics=k_full, ks=ks, out_sizes=out_sizes) for t in range(frames.shape[1])]

    @_network_call
    def stream_step(self, frame: torch.Tensor | FrameFeatures, intrinsics: torch.Tensor | None = None,
                    state: StreamState | None = None, *,
                    reset: bool = False) -> tuple[SceneFlowOutput | None, StreamState]:
        """Online estimation: feed frames one at a time; each new frame costs one encoder pass and one
        time step (the triplet ending at it), computed by the same code as ``forward``'s steps.

        ``frame (B, 3, H, W)`` in [0, 1] with ``intrinsics (B, 3, 3)`` at (H, W) (the same for every frame
        of a stream), or a frame of ``encode_frames`` (then ``intrinsics`` is not needed). Returns (the
        output of the triplet centred at the previous frame, S = 1 in the ``SceneFlowOutput`` layout;
        None for the first two frames of a stream, the new state). ``reset=True`` drops the recurrent
        states before this step, which then starts afresh like the first triplet of a clip (the last two
        frames' features are kept). Streaming the frames of ``encode_frames(clip)`` gives ``forward(clip)``
        bit for bit; encoding frame by frame differs from the batched encoder pass by float32 rounding.
        """
        if not isinstance(frame, FrameFeatures):
            if not isinstance(frame, torch.Tensor) or frame.ndim != 4:
                got = tuple(frame.shape) if isinstance(frame, torch.Tensor) else type(frame).__name__
                raise ValueError(f"stream_step: frame must be (B, 3, H, W), got {got}")
            clip = frame[:, None].expand(-1, self.min_frames, -1, -1, -1)  # checked as a clip of one frame
            self._check_inputs(clip, intrinsics)
            (frame,) = self.encode_frames(frame[:, None], intrinsics)
        if reset and state is not None:
            state.recurrent = None
        step, state = self._advance(frame, state)
        if step is None:
            return None, state
        sf_f, sf_b, disp = ([x[:, None] for x in maps] for maps in step)  # a single time step, S = 1
        return SceneFlowOutput(disparity=disp, sceneflow_forward=sf_f, sceneflow_backward=sf_b), state

    def _advance(self, frame: FrameFeatures, state: StreamState | None):
        """Append ``frame`` to the stream; run the triplet ending at it once three frames are there.
        Returns ((forward sf, backward sf, disparity) finest-first lists of ``(B, C, H_s, W_s)``, or None;
        the updated state)."""
        if state is None:
            state = StreamState(frames=[], recurrent=None)
        elif state.frames and (frame.out_sizes != state.frames[-1].out_sizes
                               or frame.features[0].shape != state.frames[-1].features[0].shape
                               or not torch.equal(frame.intrinsics, state.frames[-1].intrinsics)):
            raise ValueError(f"stream_step: the frame's size {frame.out_sizes[0]} or intrinsics differ from "
                             f"the stream's {state.frames[-1].out_sizes[0]}; start a new stream (state=None)")
        state.frames = [*state.frames[-2:], frame]
        if len(state.frames) < 3:
            return None, state
        triplet = list(zip(*(f.features for f in state.frames)))
        triplet_n = list(zip(*(f.normalized for f in state.frames)))
        b = frame.intrinsics.shape[0]
        sf, disp, levels = self._triplet(triplet, triplet_n, frame.ks, frame.intrinsics, state.recurrent)
        # Both directions are upsampled in one call, then split (interpolation is per sample).
        sf, disp = self._upsample(sf, frame.out_sizes), self._upsample(disp, frame.out_sizes)
        if self.recurrent:
            state.recurrent = _StepState(levels=levels, sceneflow=sf[0][:b], disparity=disp[0])
        state.steps += 1
        return ([x[:b] for x in sf], [x[b:] for x in sf], disp), state

    def _triplet(self, triplet, triplet_n, ks, k_full, state: _StepState | None):
        """Decode one triplet; both directions travel batched as (2B, ...) = (forward, backward).

        ``triplet``: per level (x0, x1, x2) encoder features; ``triplet_n``: the same normalized.
        Returns per level (coarsest first) the scene flow ``(2B, 3, h, w)`` (forward; backward),
        the disparity ``(B, 1, h, w)`` and the recurrent states.
        """
        flow_full = None
        if state is not None and any(d.recurrent and d.propagation.mode == "forward" for d in self.decoders):
            # The splatting flow is detached (released); the splat metric keeps its gradient.
            flow_full = sceneflow_to_optical_flow(state.sceneflow.detach(), state.disparity.detach(), k_full,
                                                  baseline=self.baseline)
        out_sf, out_d, levels = [], [], []
        sf = disp = feat = None  # estimates of the previous (coarser) level
        for lvl, ((x0, x1, x2), (x0n, x1n, x2n)) in enumerate(zip(triplet, triplet_n)):
            b = x1.shape[0]
            corr, (sf, disp, feat) = self._level_setup(  # (corr_f; corr_b)
                lvl, reference_n=(x1n, x1n), targets=(x2, x0), targets_n=(x2n, x0n), coarser=(sf, disp, feat),
                k=ks[lvl], shared_disparity=True)
            corr_f, corr_b = corr[:b], corr[b:]
            # The released run_multi reassigns x1 to its normalized version before building the decoder
            # input (models/model_monosceneflow.py, run_multi), so the decoder sees normalized features.
            pieces = [(x1n, x1n)]
            if lvl == 0:
                pieces += [(corr_f, corr_b), (corr_b, corr_f)]
            else:
                # forward: corr_f, corr_b, sf_f, -sf_b; backward: corr_b, corr_f, sf_b, -sf_f (released
                # MonoSceneFlow.run_multi)
                sf_f, sf_b = sf[:b], sf[b:]
                pieces += [(feat[:b], feat[b:]), (corr_f, corr_b), (corr_b, corr_f), (sf_f, sf_b),
                           (-sf_b, -sf_f), (disp, disp)]
            decoder = self.decoders[lvl]
            align = None
            if decoder.recurrent and state is not None:
                align = decoder.propagation.prepare(
                    flow_full=flow_full, disparity_prev_full=state.disparity, feature_prev=x0n,
                    feature_curr=x1n, sceneflow_backward=sf[b:], disparity=disp, intrinsics=ks[lvl],
                    baseline=self.baseline)
            prev = state.levels[lvl] if state is not None else None
            feat, res, logit, cell = self._decode_pair(decoder, _pair_channels(pieces), align, prev)
            # Estimates stay float32 under autocast: they feed geometry and the losses. In planes: the
            # resizing and geometry of 3- and 1-channel maps are several times slower channels-last.
            res = at_least_float32(res).contiguous()
            sf = res if lvl == 0 else sf + res
            disp = self._disparity((logit[:b] + logit[b:]) / 2, lvl)
            out_sf.append(sf)
            out_d.append(disp)
            levels.append(_LevelState(hidden=feat, cell=cell) if decoder.recurrent else None)
        return out_sf, out_d, levels

    def _decode_pair(self, decoder: SceneFlowDecoder, x: torch.Tensor, align, prev: _LevelState | None):
        """Run the level's decoder on ``x (2B, ...)`` = (forward; backward) inputs; outputs batched alike."""
        if align is None:
            return decoder(x, None)
        if self.shared_cell_state:
            b = x.shape[0] // 2
            # Released order: forward first (with the backward cell of t-1), then backward (with the new
            # forward cell). Sequential by construction.
            h, c = align(torch.cat([prev.hidden[:b], prev.cell[b:]], 1)).chunk(2, dim=1)
            out_f = decoder(x[:b], (h, c))
            h, c = align(torch.cat([prev.hidden[b:], out_f[3]], 1)).chunk(2, dim=1)
            out_b = decoder(x[b:], (h, c))
            return tuple(_cat(f, bk) for f, bk in zip(out_f, out_b))
        # Both directions' states go along the forward flow of their sample (alignments are (B, ...)).
        return decoder(x, (align(prev.hidden), align(prev.cell)))


class TwoFrameSceneFlow(_SceneFlowBase):
    """The advanced two-frame baseline: Self-Mono-SF without context network, with cost-volume
    normalization, one pyramid level less and the split decoder (paper §3.1, Table 3 last row).

    For every pair (t, t+1) of a clip (T-1 pairs): the forward pass (reference t) correlates t with the
    warped t+1 and predicts sf t->t+1 and frame t's disparity; the backward pass (reference t+1, same
    decoder) predicts sf t+1->t and frame t+1's disparity. One cost volume per direction; no LSTM.
    """

    min_frames = 2

    @_network_call
    def forward(self, frames: torch.Tensor, intrinsics: torch.Tensor) -> SceneFlowOutput:
        """``frames (B, T, 3, H, W)`` in [0, 1], ``intrinsics (B, 3, 3)`` -> T-1 pair steps."""
        self._check_inputs(frames, intrinsics)
        feats, normalized, ks, out_sizes = self._encode(frames, intrinsics)
        steps = [[], [], [], []]
        for t in range(frames.shape[1] - 1):
            per_level = self._pair([(f[:, t], f[:, t + 1]) for f in feats],
                                   [(n[:, t], n[:, t + 1]) for n in normalized], ks)
            for acc, maps in zip(steps, per_level):
                acc.append(self._upsample(maps, out_sizes))
        sf_f, sf_b, disp, disp_next = (_stack(s) for s in steps)
        return SceneFlowOutput(disparity=disp, sceneflow_forward=sf_f, sceneflow_backward=sf_b,
                               disparity_next=disp_next)

    def _pair(self, pair, pair_n, ks):
        """Decode one pair; both directions travel batched as (2B, ...) = (forward, backward).
        ``pair``: per level the encoder features (xa, xb); ``pair_n``: the same normalized."""
        out = [[], [], [], []]
        sf = disp = feat = None  # estimates of the previous (coarser) level
        for lvl, ((xa, xb), (xan, xbn)) in enumerate(zip(pair, pair_n)):
            b = xa.shape[0]
            corr, (sf, disp, feat) = self._level_setup(
                lvl, reference_n=(xan, xbn), targets=(xb, xa), targets_n=(xbn, xan), coarser=(sf, disp, feat),
                k=ks[lvl], shared_disparity=False)
            # Channel order: ref, corr (level 0); ref, feat, corr, sf, disp (finer levels).
            inputs = [corr] if lvl == 0 else [feat, corr, sf, disp]
            # Normalized reference features, as in the multi-frame decoder (released run_multi).
            halves = [(xan, xbn), *((x[:b], x[b:]) for x in inputs)]
            feat, res, logit, _ = self.decoders[lvl](_pair_channels(halves))
            # Estimates stay float32 under autocast: they feed geometry and the losses. In planes: the
            # resizing and geometry of 3- and 1-channel maps are several times slower channels-last.
            res = at_least_float32(res).contiguous()
            sf = res if lvl == 0 else sf + res
            disp = self._disparity(logit, lvl)
            for acc, x in zip(out, (sf[:b], sf[b:], disp[:b], disp[b:])):
                acc.append(x)
        return out
