"""Self-supervised loss of Multi-Mono-SF (paper §3.3 eq. 3, supp. eq. 7-14; released losses.py,
Loss_SceneFlow_SelfSup_Multi).

total = L_dp * (m / L_dp) + L_sf * (m / L_sf), m = max(L_dp, L_sf), factors detached (the paper's
per-iteration lambda_sf), with, at every output scale s (weights w_s = 4, 2, 1, 1):

* L_dp(s) = photo(I_L, warp(I_R, d_L); O_stereo) + 0.1 * smooth(d_L; I_L) / 2^s, over all centre frames;
* L_sf(s) = photo(src, tgt@coord_f; O_f) + photo(tgt, src@coord_b; O_b)
            + 0.2 * [point(O_f) + point(O_b)]
            + 1000 * [smooth(sf_f; src; |P_src|) + smooth(sf_b; tgt; |P_tgt|)] / 2^s
  over consecutive centre-frame pairs (src, tgt), using sf_f of src and sf_b of tgt.

Each per-scale term is one masked mean pooled over the batch x frames (or pairs), as released.

Frame layout (``_layout``), following ``SceneFlowOutput``:
* multi-frame presets: T >= 4 input frames, S = T-2 time steps (centre frames 1..T-2). Disparity loss
  on all of them; scene-flow loss on pairs (k, k+1) of time steps with sf_f[k] and sf_b[k+1].
* two-frame baseline (``output.disparity_next`` set): S = T-1 frame pairs (k, k+1) with disparity
  (frame k), disparity_next (frame k+1), sf_f (k -> k+1) and sf_b (k+1 -> k) all from step k. The
  disparity loss covers both disparities of every pair (as Self-Mono-SF, but pooled into one mean
  instead of summed); the scene-flow loss uses sf_f[k] and sf_b[k] of the same step. The right
  view's ``disparity_next`` must then be passed as ``disparity_right_next``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F

from mmsf.geometry import backproject, disp_to_depth, pixel_grid, project, scale_intrinsics
from mmsf.losses.census import census_loss, masked_mean, occlusion_aware_census_loss, zero_border
from mmsf.losses.occlusion import OCCLUSION_MASKS, stereo_disocclusion_mask
from mmsf.losses.photometric import brightness_ssim_loss
from mmsf.losses.smoothness import edge_aware_smoothness
from mmsf.losses.warp import VALID_SAMPLE_TOL, reconstruct, warp_right_to_left
from mmsf.ops.reductions import channel_norm
from mmsf.wild.scale_fit import DisparityFit, search_disparity_scale

PHOTOMETRIC_LOSSES: dict[str, Callable[..., torch.Tensor]] = {
    "occ_census": occlusion_aware_census_loss,
    "census": census_loss,
    "brightness_ssim": brightness_ssim_loss,
}
COORD_CLAMP = 1.5  # projected coordinates clamped to [-1.5 W, 1.5 W] (released pts2pixel)
POINT_NORM_EPS = 1e-8


@dataclass(frozen=True)
class SelfSupLossConfig:
    """Weights and variants of the self-supervised loss (defaults: the paper / released code).

    photometric: per-pixel photometric measure of every image term.
    occlusion: how the scene-flow masks O_f / O_b are found (the stereo mask of the disparity loss is
    always the disocclusion of the right disparity, see ``disparity_terms``).
    official_border_propagation: the released census zeroes the 3-px border of the mask *in place*;
    because the stereo mask is already boolean this leaks into the stereo mask reused by the
    scene-flow terms and into O_f / O_b reused by the 3D point term. True reproduces that: the 3D point
    term ignores the border, and the occlusion-aware census of the scene-flow image terms treats border
    neighbours as occluded. False (our default) lets each photometric call ignore the border of its
    own copy only: the point term covers the whole image and border neighbours count in the census.
    """

    photometric: Literal["occ_census", "census", "brightness_ssim"] = "occ_census"
    occlusion: Literal["disocclusion", "fb_check"] = "disocclusion"
    scale_weights: tuple[float, ...] = (4.0, 2.0, 1.0, 1.0)
    disp_smooth_weight: float = 0.1
    point_weight: float = 0.2
    sf_smooth_weight: float = 1000.0
    smooth_beta: float = 150.0
    census_border: int = 3
    official_border_propagation: bool = False
    # Not in the paper (0 = the released loss): weight of a photometric + smoothness term on the two
    # outer flows of a clip, sf_b of the first step (centre 1 -> frame 0) and sf_f of the last step
    # (centre T-2 -> frame T-1). The released loss never trains them, yet the last step's forward flow
    # is what KITTI evaluation reports: it only becomes right once the shared decoder has learnt to tell
    # the directions apart, which takes far longer than a short CPU run (there it mirrors the backward
    # flow and points the wrong way). Masked by stereo visibility and by staying inside the image (no
    # disocclusion mask exists for them: the flow from the outer frame is not estimated).
    outer_flow_weight: float = 0.0
    # The released loss's two sampling conventions (losses.py ``_apply_disparity``, utils/sceneflow_util.py
    # ``reconstructImg`` / ``reconstructPts``). Ours: the right image is sampled at u - d * W (the pixel
    # disparity the depth conversion uses) and a reconstruction is kept where the sampled ones-map is
    # >= 1 - 1e-4. Released: u - d * (W - 1), and >= 1.0 exactly, which drops interior pixels whose four
    # bilinear weights round to 1 - 1ulp (docs/deviations.md). ``RELEASED_SELFSUP_LOSS`` sets both.
    released_disparity_warp: bool = False
    inside_tolerance: float = 1e-4
    # Training in the wild (supplementary "Self-Supervised Learning in the Wild", eq. 15; released
    # --calculate_disparity_scale): the disparity term sees a * d + b, a and b fitted per stereo pair
    # against the network's own stereo flow (mmsf.wild.pseudo_disparity.fit_batch_scale, done by the
    # training step and passed as ``selfsup_loss(disparity_scale=...)``); the scene-flow terms keep the
    # normalised d.
    # Use with a model built with disparity_normalization (preset ``wild``). fit_min_pixels: fewer valid
    # pseudo-disparity pixels than this give the scale-only fallback (mmsf.wild.scale_fit).
    disparity_fit: bool = False
    fit_min_pixels: int = 64
    # Where the fit's pseudo disparity comes from. "network" (supplementary, released
    # find_disparity_scale): the network's own left -> right optical flow. "sgbm" (not in the paper,
    # docs/deviations.md): OpenCV's semi-global block matching on the same stereo pair
    # (mmsf.wild.pseudo_disparity.sgbm_pseudo_disparity), for a network whose optical flow is still too
    # short to measure the disparity (a model initialised from a short self-supervised run).
    pseudo_disparity: Literal["network", "sgbm"] = "network"
    # How (a, b) are fitted. "affine" (supplementary eq. 15, released compute_disparity_scale): least
    # squares of d_pseudo ~ a d + b. "ratio" (not in the paper, docs/deviations.md): b = 0 and a the
    # median of d_pseudo / d (mmsf.wild.scale_fit.fit_disparity_ratio). "search" (not in the paper,
    # docs/deviations.md): b = 0 and a the minimiser of the disparity term's own photometric loss at the
    # finest scale over a log grid (``disparity_scale_search``); no pseudo disparity (pseudo_disparity
    # is not used).
    disparity_fit_mode: Literal["affine", "ratio", "search"] = "affine"
    # Not in the paper (docs/deviations.md): where the image terms (photometric, 3D point, occlusion
    # masks) of each scale are computed. "level" (paper, released): at the scale's own resolution, the
    # images downsampled to it. "input": at the network-input resolution, the scale's disparity and scene
    # flow bilinearly upsampled to it (Monodepth2, Godard et al. ICCV 2019, §3.3 "multi-scale
    # estimation"); the smoothness terms stay at the scale's resolution. At a 64x208 input the coarse
    # scales are 8x26 and smaller, where a 7x7 census compares mostly padding and scores zero motion
    # better than the true motion, so "level" leaves the flow without a photometric signal.
    photometric_resolution: Literal["level", "input"] = "level"

    def __post_init__(self) -> None:
        if not 0.0 <= self.inside_tolerance < 1.0:
            raise ValueError(f"loss.inside_tolerance must be in [0, 1), got {self.inside_tolerance}")
        if self.fit_min_pixels < 2:
            raise ValueError(f"loss.fit_min_pixels must be >= 2, got {self.fit_min_pixels}")
        if self.disparity_fit_mode not in ("affine", "ratio", "search"):
            raise ValueError(f"loss.disparity_fit_mode must be 'affine', 'ratio' or 'search', got "
                             f"{self.disparity_fit_mode!r}")
        if self.pseudo_disparity not in ("network", "sgbm"):
            raise ValueError(f"loss.pseudo_disparity must be 'network' or 'sgbm', got "
                             f"{self.pseudo_disparity!r}")
        if self.photometric_resolution not in ("level", "input"):
            raise ValueError(f"loss.photometric_resolution must be 'level' or 'input', got "
                             f"{self.photometric_resolution!r}")


RELEASED_SELFSUP_LOSS = SelfSupLossConfig(official_border_propagation=True, released_disparity_warp=True,
                                          inside_tolerance=0.0)
"""The released ``Loss_SceneFlow_SelfSup_Multi`` (losses.py) exactly: border leak, d * (W - 1), exact test."""


def max_balance(terms: Sequence[torch.Tensor]) -> torch.Tensor:
    """sum_i t_i * (m / t_i), m = max_i t_i, factors detached: every term scaled to the largest.

    A term that is exactly 0 keeps factor 1 (it has no gradient to scale and would give 0/0).
    """
    values = torch.stack([t.detach() for t in terms])
    peak = values.max()
    total = terms[0].new_zeros(())
    for term, value in zip(terms, values):
        factor = torch.where(value > 0, peak / torch.where(value > 0, value, 1.0), 1.0)
        total = total + term * factor
    return total


@dataclass(frozen=True)
class _Layout:
    frames: list[int]  # input frame of each disparity time step (after stacking disparity_next)
    src: list[int]  # per pair: disparity time step of the source (its image, mask, disparity)
    tgt: list[int]  # per pair: disparity time step of the target
    sf_forward: list[int]  # per pair: time step holding sf_f (src -> tgt)
    sf_backward: list[int]  # per pair: time step holding sf_b (tgt -> src)


def _layout(num_frames: int, num_steps: int, two_frame: bool) -> _Layout:
    if two_frame and num_steps == num_frames - 1 >= 1:
        pairs = list(range(num_steps))
        return _Layout(pairs + [k + 1 for k in pairs], pairs, [num_steps + k for k in pairs], pairs, pairs)
    if not two_frame and num_frames >= 4 and num_steps == num_frames - 2:
        pairs = list(range(num_steps - 1))
        return _Layout(list(range(1, num_frames - 1)), pairs, [k + 1 for k in pairs], pairs,
                       [k + 1 for k in pairs])
    raise ValueError(
        f"selfsup_loss: cannot pair {num_frames} input frames with {num_steps} output time steps "
        f"({'two-frame' if two_frame else 'multi-frame'} output); expected T-2 >= 2 steps for the "
        "multi-frame presets (T >= 4) or T-1 steps for the two-frame baseline"
    )


def _flat(x: torch.Tensor) -> torch.Tensor:
    """(B, N, C, H, W) -> (B*N, C, H, W)."""
    return x.reshape(-1, *x.shape[2:])


def _steps(x: torch.Tensor, index: list[int]) -> torch.Tensor:
    """Flattened ``(B*len(index), C, H, W)`` of the time steps ``index`` of ``(B, N, C, H, W)``."""
    return _flat(x[:, index])


def _resize(images: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    if tuple(images.shape[-2:]) == tuple(hw):
        return images
    return F.interpolate(images, size=hw, mode="bilinear", align_corners=True)


def disparity_terms(
    *,
    left: torch.Tensor,
    right: torch.Tensor,
    disparity: torch.Tensor,
    disparity_right: torch.Tensor,
    photometric: Callable[..., torch.Tensor],
    beta: float,
    border: int,
    released_shift: bool = False,
    scale: tuple[torch.Tensor, torch.Tensor] | None = None,
    with_smoothness: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Photometric and smoothness terms of the disparity loss at one scale.

    left, right ``(N, 3, H, W)``; disparity, disparity_right ``(N, 1, H, W)`` (fraction of width).
    scale: (a, b) each ``(N,)``: the warp and the stereo mask use a * d + b (both views, released
    depth_loss_left_img); the smoothness keeps the unscaled d, as released.
    Returns (photo, smooth, stereo visibility ``(N, 1, H, W)`` bool); smooth is not yet divided by 2^s
    (None with ``with_smoothness=False``).
    The stereo mask is always the disocclusion of the right disparity (paper supp.: O^disp from forward
    warping the right disparity), whatever ``occlusion`` the scene-flow terms use: a mask that depends
    on the estimate being trained (a left-right check on d_L) lets a wrong disparity hide itself by
    marking everything occluded.
    """
    smoothed = disparity
    if scale is not None:
        a, b = (x.to(disparity.dtype).reshape(-1, 1, 1, 1) for x in scale)
        disparity, disparity_right = a * disparity + b, a * disparity_right + b
    visible = stereo_disocclusion_mask(disparity_right=disparity_right)
    reconstructed = warp_right_to_left(right, disparity, released_shift=released_shift)
    photo = photometric(image=left, reconstructed=reconstructed, mask=visible, border=border)
    smooth = edge_aware_smoothness(field=smoothed, image=left, beta=beta) if with_smoothness else None
    return photo, smooth, visible


def sceneflow_terms(
    *,
    image_src: torch.Tensor,
    image_tgt: torch.Tensor,
    disparity_src: torch.Tensor,
    disparity_tgt: torch.Tensor,
    sf_forward: torch.Tensor,
    sf_backward: torch.Tensor,
    visible_src: torch.Tensor,
    visible_tgt: torch.Tensor,
    k: torch.Tensor,
    baseline: torch.Tensor,
    photometric: Callable[..., torch.Tensor],
    occlusion: Callable[..., torch.Tensor],
    beta: float,
    border: int,
    propagate_border: Callable[[torch.Tensor, int], torch.Tensor] | None,
    inside_tolerance: float = VALID_SAMPLE_TOL,
    with_smoothness: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Photometric, 3D point and 3D smoothness terms of the scene-flow loss at one scale.

    images ``(P, 3, H, W)``; disparities ``(P, 1, H, W)`` (fraction of width); sf ``(P, 3, H, W)`` metres;
    visible_* stereo visibility ``(P, 1, H, W)`` bool; k ``(P, 3, 3)`` valid at (H, W); baseline ``(P,)``.
    Returns (photo, point, smooth), each summed over both directions; smooth not yet divided by 2^s.
    ``inside_tolerance``: see ``warp.reconstruct`` (0 = the released exact inside test).
    ``propagate_border``: applied to both visibility masks before the 3D point term (the released border
    zeroing, ``census.zero_border``); None leaves them as they are.
    ``with_smoothness=False``: smooth is None (``sceneflow_smoothness`` computes it elsewhere).
    """
    h, w = image_src.shape[-2:]
    tol = inside_tolerance
    fx = k[:, 0, 0]
    points_src = backproject(disp_to_depth(disparity_src * w, fx, baseline), k)
    points_tgt = backproject(disp_to_depth(disparity_tgt * w, fx, baseline), k)
    moved_src, moved_tgt = points_src + sf_forward, points_tgt + sf_backward
    coord_f = project(moved_src, k).clamp(-COORD_CLAMP * w, COORD_CLAMP * w)
    coord_b = project(moved_tgt, k).clamp(-COORD_CLAMP * w, COORD_CLAMP * w)
    grid = pixel_grid(h, w, device=image_src.device, dtype=image_src.dtype)
    flow_f, flow_b = coord_f - grid, coord_b - grid
    visible_f = occlusion(flow_ab=flow_f, flow_ba=flow_b) & visible_src.bool()
    visible_b = occlusion(flow_ab=flow_b, flow_ba=flow_f) & visible_tgt.bool()

    photo = photometric(image=image_src, reconstructed=reconstruct(image_tgt, coord_f, tol), mask=visible_f,
                        border=border) + photometric(
        image=image_tgt, reconstructed=reconstruct(image_src, coord_b, tol), mask=visible_b, border=border)

    if propagate_border is not None:
        visible_f, visible_b = propagate_border(visible_f, border), propagate_border(visible_b, border)
    norm_src = channel_norm(points_src)
    norm_tgt = channel_norm(points_tgt)
    dist_f = channel_norm(moved_src - reconstruct(points_tgt, coord_f, tol))
    dist_b = channel_norm(moved_tgt - reconstruct(points_src, coord_b, tol))
    point = masked_mean(dist_f / (norm_src + POINT_NORM_EPS), visible_f) + masked_mean(
        dist_b / (norm_tgt + POINT_NORM_EPS), visible_b)

    smooth = None
    if with_smoothness:
        smooth = _both_smoothness(sf_forward, sf_backward, image_src, image_tgt, norm_src, norm_tgt, beta)
    return photo, point, smooth


def _both_smoothness(sf_forward, sf_backward, image_src, image_tgt, norm_src, norm_tgt, beta) -> torch.Tensor:
    """3D smoothness of both directions, each normalised by its source points' distance."""
    return edge_aware_smoothness(field=sf_forward, image=image_src, beta=beta, norm=norm_src) + (
        edge_aware_smoothness(field=sf_backward, image=image_tgt, beta=beta, norm=norm_tgt))


def sceneflow_smoothness(
    *,
    image_src: torch.Tensor,
    image_tgt: torch.Tensor,
    disparity_src: torch.Tensor,
    disparity_tgt: torch.Tensor,
    sf_forward: torch.Tensor,
    sf_backward: torch.Tensor,
    k: torch.Tensor,
    baseline: torch.Tensor,
    beta: float,
) -> torch.Tensor:
    """The 3D smoothness term of ``sceneflow_terms`` alone (same arguments and shapes), both directions."""
    w = image_src.shape[-1]
    fx = k[:, 0, 0]
    norm_src = channel_norm(backproject(disp_to_depth(disparity_src * w, fx, baseline), k))
    norm_tgt = channel_norm(backproject(disp_to_depth(disparity_tgt * w, fx, baseline), k))
    return _both_smoothness(sf_forward, sf_backward, image_src, image_tgt, norm_src, norm_tgt, beta)


def outer_flow_terms(
    *,
    image_src: torch.Tensor,
    image_tgt: torch.Tensor,
    disparity_src: torch.Tensor,
    sceneflow: torch.Tensor,
    visible_src: torch.Tensor,
    k: torch.Tensor,
    baseline: torch.Tensor,
    photometric: Callable[..., torch.Tensor],
    beta: float,
    border: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric and 3D smoothness terms of one outer flow (see ``SelfSupLossConfig.outer_flow_weight``).

    images ``(P, 3, H, W)``, disparity_src ``(P, 1, H, W)`` fraction of width, sceneflow ``(P, 3, H, W)`` m
    from src to tgt, visible_src ``(P, 1, H, W)`` bool, k ``(P, 3, 3)``, baseline ``(P,)``.
    Returns (photo, smooth); smooth not yet divided by 2^s.
    """
    h, w = image_src.shape[-2:]
    points = backproject(disp_to_depth(disparity_src * w, k[:, 0, 0], baseline), k)
    coords = project(points + sceneflow, k).clamp(-COORD_CLAMP * w, COORD_CLAMP * w)
    with torch.no_grad():
        inside = reconstruct(torch.ones_like(image_src[:, :1]), coords) > 0
    photo = photometric(image=image_src, reconstructed=reconstruct(image_tgt, coords),
                        mask=inside & visible_src.bool(), border=border)
    smooth = edge_aware_smoothness(field=sceneflow, image=image_src, beta=beta,
                                   norm=channel_norm(points))
    return photo, smooth


def outer_flow_smoothness(*, image_src, image_tgt, disparity_src, sceneflow, k, baseline,
                          beta) -> torch.Tensor:
    """The 3D smoothness term of ``outer_flow_terms`` alone (same arguments and shapes)."""
    del image_tgt  # the smoothness is a property of the source view only
    w = image_src.shape[-1]
    points = backproject(disp_to_depth(disparity_src * w, k[:, 0, 0], baseline), k)
    return edge_aware_smoothness(field=sceneflow, image=image_src, beta=beta,
                                 norm=channel_norm(points))


def _stack_views(
    output: Any, disparity_right: Sequence[torch.Tensor], disparity_right_next: Sequence[torch.Tensor] | None
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per-scale left and right disparities ``(B, N, 1, h, w)``, disparity_next appended (two-frame)."""
    if output.disparity_next is None:
        return list(output.disparity), list(disparity_right)
    if disparity_right_next is None or len(disparity_right_next) != len(disparity_right):
        raise ValueError("selfsup_loss: a two-frame output (disparity_next set) needs disparity_right_next, "
                         "the right view's disparity_next, one entry per scale")
    left = [torch.cat([d, n], dim=1) for d, n in zip(output.disparity, output.disparity_next)]
    right = [torch.cat([d, n], dim=1) for d, n in zip(disparity_right, disparity_right_next)]
    return left, right


def _check_inputs(left, right, k_left, baseline, disps, disps_r, output, config) -> None:
    if left.ndim != 5 or left.shape[2] != 3 or right.shape != left.shape:
        raise ValueError(f"selfsup_loss: left/right must be (B, T, 3, H, W), got {tuple(left.shape)} "
                         f"and {tuple(right.shape)}")
    b = left.shape[0]
    if tuple(k_left.shape) != (b, 3, 3):
        raise ValueError(f"selfsup_loss: k_left must be {(b, 3, 3)}, got {tuple(k_left.shape)}")
    if tuple(baseline.shape) != (b,):
        raise ValueError(f"selfsup_loss: baseline must be ({b},), got {tuple(baseline.shape)}")
    n = len(disps)
    counts = [n] + [len(x) for x in (disps_r, output.sceneflow_forward, output.sceneflow_backward)]
    if len(set(counts)) != 1:
        raise ValueError(f"selfsup_loss: disparity, disparity_right, sceneflow_forward/backward must have "
                         f"one entry per scale, got {counts}")
    if len(config.scale_weights) != n:
        raise ValueError(f"selfsup_loss: {len(config.scale_weights)} scale_weights for {n} output scales")
    for s in range(n):
        d, dr = disps[s], disps_r[s]
        f, bw = output.sceneflow_forward[s], output.sceneflow_backward[s]
        if (d.ndim != 5 or d.shape[0] != b or d.shape[2] != 1 or dr.shape != d.shape or f.shape != bw.shape
                or f.ndim != 5 or f.shape[0] != b or f.shape[2] != 3 or f.shape[-2:] != d.shape[-2:]):
            raise ValueError(
                f"selfsup_loss: scale {s}: expected disparity (B, N, 1, h, w), disparity_right alike and "
                f"sceneflow (B, S, 3, h, w); got {tuple(d.shape)}, {tuple(dr.shape)}, {tuple(f.shape)}, "
                f"{tuple(bw.shape)}")


def _outer_flows(*, images_l, left, disp, visible, sf_forward, sf_backward, k, baseline, photometric, beta,
                 border, with_photometric=True):
    """Both outer flows of every clip at one resolution, pooled: (photo, smooth).

    images_l ``(B, N, 3, h, w)`` centre frames, disp ``(B, N, 1, h, w)``, visible ``(B, N, 1, h, w)``,
    sf_forward / sf_backward ``(B, S, 3, h, w)``, all at the resolution the terms are computed at.
    ``with_photometric=False`` returns (None, smooth) and skips the photometric term.
    """
    b, t = left.shape[:2]
    hs, ws = disp.shape[-2:]
    last = disp.shape[1] - 1
    outer_frames = _resize(_flat(left[:, [0, t - 1]]), (hs, ws)).reshape(b, 2, 3, hs, ws)
    # images_l holds the centre frames 1..T-2 (layout.frames), so index 0 is frame 1 and -1 is frame T-2
    src = torch.cat([images_l[:, 0], images_l[:, -1]])
    tgt = torch.cat([outer_frames[:, 0], outer_frames[:, 1]])
    k_s = scale_intrinsics(k.to(left.dtype), ws / left.shape[-1], hs / left.shape[-2])
    kw = dict(image_src=src, image_tgt=tgt, disparity_src=torch.cat([disp[:, 0], disp[:, last]]),
              sceneflow=torch.cat([sf_backward[:, 0], sf_forward[:, last]]), k=torch.cat([k_s, k_s]),
              baseline=torch.cat([baseline, baseline]).to(left.dtype), beta=beta)
    if not with_photometric:
        return None, outer_flow_smoothness(**kw)
    return outer_flow_terms(**kw, visible_src=torch.cat([visible[:, 0], visible[:, last]]),
                            photometric=photometric, border=border)


def _upsample(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """``(B, N, C, h, w)`` -> ``(B, N, C, *hw)``, bilinear (align_corners=True, as the image resize)."""
    b, n, c = x.shape[:3]
    return _resize(_flat(x), hw).reshape(b, n, c, *hw)


def selfsup_loss(
    *,
    left: torch.Tensor,
    right: torch.Tensor,
    k_left: torch.Tensor,
    output: Any,
    disparity_right: Sequence[torch.Tensor],
    baseline: torch.Tensor,
    detach_disparity: bool,
    config: SelfSupLossConfig,
    disparity_right_next: Sequence[torch.Tensor] | None = None,
    disparity_scale: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Self-supervised loss of one batch of clips.

    left, right: ``(B, T, 3, H, W)`` in [0, 1]; k_left ``(B, 3, 3)`` valid at (H, W); baseline ``(B,)`` m.
    output: a ``SceneFlowOutput`` (lists finest first): disparity ``(B, S, 1, h_s, w_s)`` as a fraction of
    width, sceneflow_forward/backward ``(B, S, 3, h_s, w_s)`` metres (module docstring: frame layout).
    disparity_right: right-view disparities, same shapes as ``output.disparity``, flipped back, detached;
    disparity_right_next: the right view's ``disparity_next`` (two-frame baseline only).
    detach_disparity: detach the disparity inside the scene-flow loss only (released: first 2 epochs).
    disparity_scale: with ``config.disparity_fit`` (and only then), (a, b) each ``(B, N)`` or ``(B*N,)``,
    one per stereo pair of ``disparity_frames`` (``mmsf.wild.pseudo_disparity.fit_batch_scale``); parts
    then also hold "fit_a", "fit_b" (means).
    Returns (total scalar, parts) with parts "dp", "sf", "dp_photo", "dp_smooth", "sf_photo", "sf_point",
    "sf_smooth", "total" (detached; each part is the scale-weighted sum of its raw term, so that
    dp = dp_photo + 0.1 dp_smooth and sf = sf_photo + 0.2 sf_point + 1000 sf_smooth).
    """
    disps, disps_r = _stack_views(output, disparity_right, disparity_right_next)
    _check_inputs(left, right, k_left, baseline, disps, disps_r, output, config)
    b, t, _, h, w = left.shape
    layout = _layout(t, output.sceneflow_forward[0].shape[1], output.disparity_next is not None)
    if disps[0].shape[1] != len(layout.frames):
        raise ValueError(f"selfsup_loss: {disps[0].shape[1]} disparity time steps (disparity_next included) "
                         f"for {len(layout.frames)} frames of this layout; expected one per scene-flow step")
    scale = _check_scale(disparity_scale, config, b * len(layout.frames))
    num_pairs = len(layout.src)
    photometric = PHOTOMETRIC_LOSSES[config.photometric]
    occlusion = OCCLUSION_MASKS[config.occlusion]
    propagate = zero_border if config.official_border_propagation else None
    border, beta = config.census_border, config.smooth_beta
    left_c, right_c = _flat(left[:, layout.frames]), _flat(right[:, layout.frames])
    baseline_pairs = baseline.to(left.dtype).repeat_interleave(num_pairs)

    acc = {key: left.new_zeros(()) for key in ("dp_photo", "dp_smooth", "sf_photo", "sf_point", "sf_smooth")}
    dp_total, sf_total = left.new_zeros(()), left.new_zeros(())
    for s, weight in enumerate(config.scale_weights):
        disp = disps[s]
        hs, ws = disp.shape[-2:]
        images_l, images_r = _resize(left_c, (hs, ws)), _resize(right_c, (hs, ws))
        # where the image terms are computed: this scale's resolution, or the input's (photometric_resolution)
        at_input = config.photometric_resolution == "input" and (hs, ws) != (h, w)
        hp, wp = (h, w) if at_input else (hs, ws)
        up = (lambda x: _upsample(x, (h, w))) if at_input else (lambda x: x)  # noqa: E731
        photo_l, photo_r = (left_c, right_c) if at_input else (images_l, images_r)
        photo_d, smooth_d, visible = disparity_terms(
            left=photo_l, right=photo_r, disparity=_flat(up(disp)), disparity_right=_flat(up(disps_r[s])),
            photometric=photometric, beta=beta, border=border, released_shift=config.released_disparity_warp,
            scale=scale, with_smoothness=not at_input)
        if at_input:
            smooth_d = edge_aware_smoothness(field=_flat(disp), image=images_l, beta=beta)
        smooth_d = smooth_d / 2**s
        dp_total = dp_total + weight * (photo_d + config.disp_smooth_weight * smooth_d)

        disp_sf = disp.detach() if detach_disparity else disp
        images_p = photo_l.reshape(b, -1, 3, hp, wp)
        if propagate is not None:
            visible = propagate(visible, border)
        visible = visible.reshape(b, -1, 1, hp, wp)
        k_p = scale_intrinsics(k_left.to(left.dtype), wp / w, hp / h).repeat_interleave(num_pairs, dim=0)
        sf_f, sf_b = output.sceneflow_forward[s], output.sceneflow_backward[s]
        photo_f, point_f, smooth_f = sceneflow_terms(
            image_src=_steps(images_p, layout.src), image_tgt=_steps(images_p, layout.tgt),
            disparity_src=_steps(up(disp_sf), layout.src), disparity_tgt=_steps(up(disp_sf), layout.tgt),
            sf_forward=_steps(up(sf_f), layout.sf_forward), sf_backward=_steps(up(sf_b), layout.sf_backward),
            visible_src=_steps(visible, layout.src), visible_tgt=_steps(visible, layout.tgt),
            k=k_p, baseline=baseline_pairs, photometric=photometric, occlusion=occlusion, beta=beta,
            border=border, propagate_border=propagate, inside_tolerance=config.inside_tolerance,
            with_smoothness=not at_input)
        images_s = images_l.reshape(b, -1, 3, hs, ws)
        if at_input:
            k_s = scale_intrinsics(k_left.to(left.dtype), ws / w, hs / h).repeat_interleave(num_pairs, dim=0)
            smooth_f = sceneflow_smoothness(
                image_src=_steps(images_s, layout.src), image_tgt=_steps(images_s, layout.tgt),
                disparity_src=_steps(disp_sf, layout.src), disparity_tgt=_steps(disp_sf, layout.tgt),
                sf_forward=_steps(sf_f, layout.sf_forward), sf_backward=_steps(sf_b, layout.sf_backward),
                k=k_s, baseline=baseline_pairs, beta=beta)
        smooth_f = smooth_f / 2**s
        sf_total = sf_total + weight * (photo_f + config.point_weight * point_f
                                        + config.sf_smooth_weight * smooth_f)
        if config.outer_flow_weight and output.disparity_next is None:
            common = dict(left=left, k=k_left, baseline=baseline, photometric=photometric, beta=beta,
                          border=border)
            photo_o, smooth_o = _outer_flows(images_l=images_p, disp=up(disp_sf), visible=visible,
                                             sf_forward=up(sf_f), sf_backward=up(sf_b), **common)
            if at_input:
                _, smooth_o = _outer_flows(images_l=images_s, disp=disp_sf, visible=None, sf_forward=sf_f,
                                           sf_backward=sf_b, with_photometric=False, **common)
            outer = photo_o + config.sf_smooth_weight * smooth_o / 2**s
            sf_total = sf_total + weight * config.outer_flow_weight * outer
            acc["sf_outer"] = acc.get("sf_outer", left.new_zeros(())) + weight * outer.detach()
        for key, value in (("dp_photo", photo_d), ("dp_smooth", smooth_d), ("sf_photo", photo_f),
                           ("sf_point", point_f), ("sf_smooth", smooth_f)):
            acc[key] = acc[key] + weight * value.detach()

    total = max_balance([sf_total, dp_total])
    parts = {"dp": dp_total.detach(), "sf": sf_total.detach(), **acc, "total": total.detach()}
    if scale is not None:
        parts["fit_a"], parts["fit_b"] = scale[0].mean().detach(), scale[1].mean().detach()
    return total, parts


@torch.no_grad()
def disparity_scale_search(
    *,
    left: torch.Tensor,
    right: torch.Tensor,
    output: Any,
    disparity_right: Sequence[torch.Tensor],
    disparity_right_next: Sequence[torch.Tensor] | None = None,
    config: SelfSupLossConfig,
) -> DisparityFit:
    """``loss.disparity_fit_mode: search``: per stereo pair of ``disparity_frames`` (flattened
    sample-major, as ``selfsup_loss(disparity_scale=...)`` expects), the a (b = 0) that minimises the
    photometric part of the disparity term at the finest scale, with a * d for both views
    (``mmsf.wild.scale_fit.search_disparity_scale``). Arguments as ``selfsup_loss``; one
    photometric evaluation per pair and grid point (the term pools over its batch)."""
    disps, disps_r = _stack_views(output, disparity_right, disparity_right_next)
    layout = _layout(left.shape[1], output.sceneflow_forward[0].shape[1], output.disparity_next is not None)
    d, d_r = _flat(disps[0]).detach().float(), _flat(disps_r[0]).detach().float()
    hw = tuple(d.shape[-2:])
    images_l = _resize(_flat(left[:, layout.frames]).float(), hw)
    images_r = _resize(_flat(right[:, layout.frames]).float(), hw)
    photometric = PHOTOMETRIC_LOSSES[config.photometric]

    def loss_at(a: torch.Tensor) -> torch.Tensor:
        return torch.stack([
            disparity_terms(left=images_l[i:i + 1], right=images_r[i:i + 1], disparity=d[i:i + 1],
                            disparity_right=d_r[i:i + 1], photometric=photometric, beta=config.smooth_beta,
                            border=config.census_border, released_shift=config.released_disparity_warp,
                            scale=(a[i:i + 1], torch.zeros_like(a[i:i + 1])), with_smoothness=False)[0]
            for i in range(d.shape[0])])

    return search_disparity_scale(loss_at, d.shape[0], device=d.device)


def disparity_frames(num_frames: int, output: Any) -> list[int]:
    """Input frame of each disparity time step, in the order of the disparity-term pairs (``disparity``
    then, for the two-frame baseline, ``disparity_next``): the stereo pairs whose scale
    ``selfsup_loss(disparity_scale=...)`` expects, flattened sample-major."""
    return _layout(num_frames, output.sceneflow_forward[0].shape[1], output.disparity_next is not None).frames


def _check_scale(disparity_scale, config: SelfSupLossConfig, pairs: int):
    if not config.disparity_fit:
        if disparity_scale is not None:
            raise ValueError("selfsup_loss: disparity_scale given but loss.disparity_fit is off")
        return None
    if disparity_scale is None:
        raise ValueError("selfsup_loss: loss.disparity_fit is on but no disparity_scale (a, b) was given "
                         "(mmsf.wild.pseudo_disparity.fit_batch_scale)")
    a, b_ = (torch.as_tensor(x).reshape(-1) for x in disparity_scale)
    if a.numel() != pairs or b_.numel() != pairs:
        raise ValueError(f"selfsup_loss: disparity_scale needs one (a, b) per stereo pair ({pairs}), got "
                         f"{a.numel()} and {b_.numel()}")
    return a.detach(), b_.detach()
