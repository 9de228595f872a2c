"""Intrinsics stay exact under crop / flip / scale-crop-resize / resize: a bright dot rendered where K
projects a 3D point is found, after augmentation, where the augmented K projects it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_shard_fixtures import one_torch_thread

from mmsf.data.loading.augment import StereoClip as Clip
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import process_clip

H, W = 60, 160
K = np.array([[100.0, 0.0, 70.3], [0.0, 95.0, 28.7], [0.0, 0.0, 1.0]])
BASELINE = 0.5
POINT = np.array([3.8, 0.75, 8.0])  # projects to about (117.8, 37.6) in the left view


single_thread = pytest.fixture(autouse=True)(one_torch_thread)


def project(point, k) -> np.ndarray:
    k = np.asarray(k, dtype=np.float64)
    p = k @ point
    return p[:2] / p[2]


def dot_image(uv, height=H, width=W, sigma=3.0) -> np.ndarray:
    """uint8 (H, W, 3) Gaussian dot centred at sub-pixel (u, v) (a decoded BGR frame)."""
    v, u = np.mgrid[0:height, 0:width]
    img = 255.0 * np.exp(-((u - uv[0]) ** 2 + (v - uv[1]) ** 2) / (2 * sigma**2))
    return np.repeat(np.round(img).astype(np.uint8)[..., None], 3, axis=2)


def centroid(img: torch.Tensor) -> np.ndarray:
    """Intensity-weighted centre (u, v) of a (C, H, W) or (H, W) image."""
    m = img.double()
    m = m[0] if m.dim() == 3 else m
    v, u = torch.meshgrid(torch.arange(m.shape[0], dtype=torch.float64),
                          torch.arange(m.shape[1], dtype=torch.float64), indexing="ij")
    return np.array([(m * u).sum() / m.sum(), (m * v).sum() / m.sum()])


def stereo_clip(frames=2, with_gt=False) -> Clip:
    right_point = POINT - np.array([BASELINE, 0.0, 0.0])
    left = [dot_image(project(POINT, K)) for _ in range(frames)]
    right = [dot_image(project(right_point, K)) for _ in range(frames)]
    gt = k_gt = None
    if with_gt:
        gt = {"disp_occ_0": torch.from_numpy(dot_image(project(POINT, K))[..., 0]).float()[None]}
        k_gt = K.copy()
    return Clip(left, right, K.copy(), K.copy(), BASELINE, gt, k_gt)


def expected(out: Clip, flipped: bool) -> tuple[np.ndarray, np.ndarray]:
    mirror = np.array([-1.0, 1.0, 1.0])
    right_point = POINT - np.array([BASELINE, 0.0, 0.0])
    if flipped:  # new left = mirrored old right camera; new right = mirrored old left
        return project(mirror * right_point, out.k_left), project(mirror * POINT, out.k_right)
    return project(POINT, out.k_left), project(right_point, out.k_right)


def max_error(cfg: LoaderConfig, flipped: bool, seeds=range(6)) -> float:
    worst = 0.0
    for seed in seeds:
        out = process_clip(stereo_clip(), cfg, torch.Generator().manual_seed(seed))
        exp_left, exp_right = expected(out, flipped)
        for t in range(out.left.shape[0]):
            worst = max(worst, np.abs(centroid(out.left[t]) - exp_left).max(),
                        np.abs(centroid(out.right[t]) - exp_right).max())
    return worst


TRAIN = LoaderConfig(height=40, width=96, crop_hw=(56, 150), augment=True, photometric_p=0.0)


@pytest.mark.parametrize("flip_p", [0.0, 1.0])
def test_crop_flip_scale_crop_resize_keep_the_point_in_place(flip_p):
    cfg = dataclasses.replace(TRAIN, flip_p=flip_p)
    assert max_error(cfg, flipped=flip_p == 1.0) < 0.05


def test_resize_only_keeps_the_point_in_place():
    cfg = LoaderConfig(height=40, width=96, augment=False)
    assert max_error(cfg, flipped=False, seeds=[0]) < 0.05
    cfg = LoaderConfig(height=40, width=96, crop_hw=(56, 150), augment=False)  # centre crop + resize
    assert max_error(cfg, flipped=False, seeds=[0]) < 0.05


def test_released_conventions_are_measurably_off():
    # The check above can fail: the released cx' = W - cx and W'/w scale miss the dot.
    for flip_p in (0.0, 1.0):
        cfg = dataclasses.replace(TRAIN, flip_p=flip_p, exact_intrinsics=False)
        assert max_error(cfg, flipped=flip_p == 1.0) > 0.15


def test_gt_is_cropped_not_resized_and_k_gt_is_the_cropped_k():
    cfg = dataclasses.replace(TRAIN, flip_p=1.0)  # GT samples are never flipped
    for seed in range(4):
        out = process_clip(stereo_clip(with_gt=True), cfg, torch.Generator().manual_seed(seed))
        gt = out.gt["disp_occ_0"]
        # cropped to the scale-crop window (inside the 56x150 dataset crop), never resized
        assert 0.93 * 56 - 1 <= gt.shape[1] <= 56 and 0.93 * 150 - 1 <= gt.shape[2] <= 150
        assert out.left.shape[-2:] == (40, 96)
        assert out.k_gt[0, 0] == K[0, 0] and out.k_gt[1, 1] == K[1, 1]
        assert np.abs(centroid(gt) - project(POINT, out.k_gt)).max() < 0.02
        # the network input upsampled to the GT size (what the supervised loss and the metric do)
        # lands on the GT's pixel grid
        up = torch.nn.functional.interpolate(out.left[0][None], size=tuple(gt.shape[-2:]), mode="bilinear",
                                             align_corners=True)[0]
        assert np.abs(centroid(up) - centroid(gt)).max() < 0.1
        exp_left, _ = expected(out, flipped=False)
        assert np.abs(centroid(out.left[0]) - exp_left).max() < 0.05


def test_photometric_is_shared_by_all_frames_and_views():
    cfg = LoaderConfig(height=60, width=160, augment=True, photometric_p=1.0, flip_p=0.0,
                       scale_range=(1.0, 1.0))
    clip = stereo_clip(frames=3)
    grey = [np.full((H, W, 3), 128, dtype=np.uint8) for _ in range(3)]
    clip = dataclasses.replace(clip, left=grey, right=[g.copy() for g in grey])
    out = process_clip(clip, cfg, torch.Generator().manual_seed(0))
    colours = torch.cat([out.left, out.right]).mean(dim=(2, 3))  # (2T, 3)
    assert torch.allclose(colours, colours[:1].expand_as(colours), atol=1e-6)
    assert not torch.allclose(colours[0], torch.full((3,), 128 / 255), atol=1e-3)
    assert out.left.min() >= 0 and out.left.max() <= 1


def test_exact_k_is_the_inverse_warp_applied_to_the_source_k():
    from mmsf.data.loading import augment
    gen = torch.Generator().manual_seed(3)
    clip = augment.random_crop(stereo_clip(), crop_hw=(56, 150), gen=gen)
    for flipped in (False, True):
        c = augment.flip(clip) if flipped else clip
        c = augment.random_scale_crop_resize(c, out_hw=(40, 96), scale_range=(0.9, 0.95),
                                             max_translation=0.07, gen=gen)
        mirror = np.diag([-1.0, 1.0, 1.0]) if flipped else np.eye(3)
        assert np.allclose(c.k_left, np.linalg.inv(c.to_source) @ K @ mirror, atol=1e-9)


def test_photometric_table_equals_the_float_formula_on_uint8_levels():
    from mmsf.data.loading import augment
    frames = [np.random.default_rng(i).integers(0, 256, (H, W, 3), dtype=np.uint8) for i in range(2)]
    clip = Clip(frames, frames, K.copy(), K.copy(), BASELINE)
    colour = torch.tensor([0.85, 1.0, 1.15], dtype=torch.float64)
    out = augment.render(augment.photometric(clip, gamma=1.1, brightness=1.7, colour=colour))
    x = torch.from_numpy(np.stack(frames)[..., ::-1].transpose(0, 3, 1, 2).copy()) / 255.0  # RGB float
    ref = (x.clamp(min=0.0) ** 1.1 * (1.7 * colour.float().view(1, 3, 1, 1))).clamp(0.0, 1.0)
    assert out.left.dtype == torch.float32 and torch.equal(out.left, ref)
