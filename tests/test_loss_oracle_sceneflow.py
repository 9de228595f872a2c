"""Oracle test of the self-supervised scene-flow loss on the real synthetic renderer.

A tiny drive is rendered (64x208, 4 frames: centre frames 1 and 2, one scene-flow pair); the exact
disparity and the exact forward (1 -> 2) and backward (2 -> 1) scene flow come from the scene geometry
(``mmsf.synth.oracle``: sky at the 80 m depth clamp). The true scene flow must give a clearly lower
scene-flow photometric loss than zero flow, than a wrongly scaled / offset flow and than the
time-reversed flow; and the scene-flow terms must be invariant under a horizontal flip of the whole pair
(geometry's flip convention). This guards the loss, the geometry, the warping and the time direction
end to end.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmsf.geometry import flip_image, flip_intrinsics, flip_sceneflow
from mmsf.losses import SelfSupLossConfig, selfsup_loss
from mmsf.losses.occlusion import OCCLUSION_MASKS
from mmsf.losses.selfsup import PHOTOMETRIC_LOSSES, sceneflow_terms
from mmsf.models.outputs import SceneFlowOutput
from mmsf.synth.oracle import oracle_clip, output_pyramid
from mmsf.synth.scene import make_drive_scene

H, W, T = 64, 208, 4
SCALES = 4


def _pyramid(x: torch.Tensor) -> list[torch.Tensor]:
    return output_pyramid(x, SCALES)


@pytest.fixture(scope="module", params=[5, 7])
def world(request):
    scene = make_drive_scene(seed=request.param, drive_index=1, num_frames=T, anchor_frames=(1,),
                             height=H, width=W)
    clip = oracle_clip(scene, 0, T)
    return dict(left=clip.left, right=clip.right, k=clip.k, baseline=clip.baseline, disp=clip.disparity,
                disp_r=clip.disparity_right, sf_f=clip.sceneflow_forward, sf_b=clip.sceneflow_backward)


def _sf_photo(world, sf_f: torch.Tensor, sf_b: torch.Tensor) -> float:
    output = SceneFlowOutput(disparity=_pyramid(world["disp"]), sceneflow_forward=_pyramid(sf_f),
                             sceneflow_backward=_pyramid(sf_b))
    _, parts = selfsup_loss(left=world["left"], right=world["right"], k_left=world["k"], output=output,
                            disparity_right=_pyramid(world["disp_r"]), baseline=world["baseline"],
                            detach_disparity=False, config=SelfSupLossConfig())
    return float(parts["sf_photo"])


def test_oracle_sceneflow_beats_zero_and_perturbed_flow(world):
    sf_f, sf_b = world["sf_f"], world["sf_b"]
    assert float(sf_f[:, :, 2].mean()) < -0.3, "the camera drives forward: points approach it"
    oracle = _sf_photo(world, sf_f, sf_b)
    offset = torch.tensor([0.3, 0.0, 0.0]).reshape(1, 1, 3, 1, 1)
    wrong = {
        "zero": _sf_photo(world, 0 * sf_f, 0 * sf_b),
        "x1.5": _sf_photo(world, 1.5 * sf_f, 1.5 * sf_b),
        "x0.5": _sf_photo(world, 0.5 * sf_f, 0.5 * sf_b),
        "+0.3 m in x": _sf_photo(world, sf_f + offset, sf_b - offset),
        "time-reversed": _sf_photo(world, sf_b, sf_f),
    }
    for name, value in wrong.items():
        assert oracle < 0.92 * value, f"oracle sf_photo {oracle:.3f} not clearly below {name}: {value:.3f}"


def _pair_terms(world, *, flip: bool) -> tuple[float, float]:
    """Scene-flow photometric and point terms of the pair (1, 2) at full resolution, optionally flipped."""
    src, tgt = world["left"][:, 1], world["left"][:, 2]
    d_src, d_tgt = world["disp"][:, 0], world["disp"][:, 1]
    sf_f, sf_b, k = world["sf_f"][:, 0], world["sf_b"][:, 1], world["k"]
    if flip:  # mirrored pixel u -> W-1-u: cx' = (W - 1) - cx, scene flow x negated
        src, tgt, d_src, d_tgt = (flip_image(x) for x in (src, tgt, d_src, d_tgt))
        sf_f, sf_b, k = flip_sceneflow(sf_f), flip_sceneflow(sf_b), flip_intrinsics(k, W - 1)
    visible = torch.ones_like(d_src, dtype=torch.bool)
    photo, point, _ = sceneflow_terms(
        image_src=src, image_tgt=tgt, disparity_src=d_src, disparity_tgt=d_tgt, sf_forward=sf_f,
        sf_backward=sf_b, visible_src=visible, visible_tgt=visible, k=k, baseline=world["baseline"],
        photometric=PHOTOMETRIC_LOSSES["occ_census"], occlusion=OCCLUSION_MASKS["disocclusion"],
        beta=150.0, border=3, propagate_border=lambda mask, border: mask)
    return float(photo), float(point)


def test_sceneflow_terms_are_flip_invariant(world):
    plain, flipped = _pair_terms(world, flip=False), _pair_terms(world, flip=True)
    # exact under cx' = (W - 1) - cx; the released cx' = W - cx already differs by ~0.4 %
    np.testing.assert_allclose(flipped, plain, rtol=1e-4)


def _sf_photo_at(world, sf_f: torch.Tensor, sf_b: torch.Tensor, *, resolution: str,
                 scales: list[int]) -> float:
    """sf_photo of the oracle world's disparity with this scene flow, only the given scales weighted."""
    output = SceneFlowOutput(disparity=_pyramid(world["disp"]), sceneflow_forward=_pyramid(sf_f),
                             sceneflow_backward=_pyramid(sf_b))
    weights = tuple(1.0 if s in scales else 0.0 for s in range(SCALES))
    config = SelfSupLossConfig(scale_weights=weights, photometric_resolution=resolution)
    _, parts = selfsup_loss(left=world["left"], right=world["right"], k_left=world["k"], output=output,
                            disparity_right=_pyramid(world["disp_r"]), baseline=world["baseline"],
                            detach_disparity=False, config=config)
    return float(parts["sf_photo"])


def test_input_resolution_photometric_keeps_the_motion_signal_of_coarse_scales(world):
    """At the coarsest scale (8x26 for a 64x208 input) the census compares mostly padding: computed there
    it scores zero motion as well as or better than the true motion (measured: 5 % and 23 % better on the
    two drives); computed at the input resolution from the same upsampled 8x26 scene flow, the true motion
    wins by about 28 %."""
    sf_f, sf_b = world["sf_f"], world["sf_b"]
    coarse = [SCALES - 1]
    level = {name: _sf_photo_at(world, f, b, resolution="level", scales=coarse)
             for name, (f, b) in {"oracle": (sf_f, sf_b), "zero": (0 * sf_f, 0 * sf_b)}.items()}
    full = {name: _sf_photo_at(world, f, b, resolution="input", scales=coarse)
            for name, (f, b) in {"oracle": (sf_f, sf_b), "zero": (0 * sf_f, 0 * sf_b)}.items()}
    level_margin = 1 - level["oracle"] / level["zero"]
    full_margin = 1 - full["oracle"] / full["zero"]
    print(f"coarsest scale: level margin {level_margin:.3f}, input margin {full_margin:.3f}")
    assert level_margin < 0.05, f"level: oracle {level['oracle']:.3f} vs zero {level['zero']:.3f}"
    assert full_margin > 0.15, f"input resolution: oracle {full['oracle']:.3f} vs zero {full['zero']:.3f}"
    assert full_margin > 2 * level_margin, (level, full)


def test_input_resolution_is_the_level_loss_at_the_finest_scale(world):
    """The finest scale is at the input resolution already: both settings give the same terms there."""
    sf_f, sf_b = world["sf_f"], world["sf_b"]
    level = _sf_photo_at(world, sf_f, sf_b, resolution="level", scales=[0])
    assert _sf_photo_at(world, sf_f, sf_b, resolution="input", scales=[0]) == pytest.approx(level, rel=1e-6)
