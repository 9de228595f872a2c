"""Backward-warping helpers of the self-supervised loss (released utils/sceneflow_util.py; losses.py,
Loss_SceneFlow_SelfSup_Multi).

All sampling is bilinear with zero padding and ``align_corners=True`` (pixel u maps to
-1 + 2u/(W-1)), as in the released code.
"""

from __future__ import annotations

import torch

from mmsf.geometry import pixel_grid
from mmsf.ops.sampling import sample

# Released code (losses.py, reconstructImg / reconstructPts) keeps a reconstructed pixel only if the
# bilinearly sampled ones-map is >= 1.0 exactly. In floating point the four bilinear weights of an
# in-bounds fractional position can sum to 1 - 1ulp, which drops arbitrary interior pixels; by default
# we accept anything within this tolerance instead (``SelfSupLossConfig.inside_tolerance``; 0 = released).
VALID_SAMPLE_TOL = 1e-4


def reconstruct(values: torch.Tensor, coords_px: torch.Tensor,
                tolerance: float = VALID_SAMPLE_TOL) -> torch.Tensor:
    """Samples of ``values`` at ``coords_px``, zeroed where the bilinear footprint leaves the image.

    values ``(B, C, H, W)``, coords_px ``(B, 2, H, W)`` -> ``(B, C, H, W)`` (released reconstructImg/Pts).
    A pixel is inside when the sampled ones-map is >= 1 - ``tolerance`` (0: the released exact test).
    """
    warped = sample(values, coords_px)
    with torch.no_grad():
        ones = torch.ones_like(values[:, :1])
        inside = sample(ones, coords_px) >= 1.0 - tolerance
    return warped * inside.to(warped.dtype)


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor, *, released_shift: bool = False
                       ) -> torch.Tensor:
    """Left view synthesised from the right image: I_R sampled at (u - d * W, v).

    right ``(B, 3, H, W)``; disparity ``(B, 1, H, W)`` as a fraction of the width W. Out-of-image
    samples are 0 (zero padding, no zeroing mask, as released).
    Deviation: the released code (losses.py, ``_apply_disparity``) shifts by d * (W - 1)
    pixels (a normalised shift under align_corners=True); we shift by d * W, the pixel disparity its
    depth conversion uses. ``released_shift=True`` reproduces d * (W - 1).
    """
    b, _, h, w = right.shape
    grid = pixel_grid(h, w, device=right.device, dtype=right.dtype).expand(b, -1, -1, -1)
    scale = w - 1 if released_shift else w
    shift = torch.cat([disparity * scale, torch.zeros_like(disparity)], dim=1)
    return sample(right, grid - shift)
