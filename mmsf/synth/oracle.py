"""The exact geometry of a rendered clip in the network's output terms (disparity and 3D scene flow).

What a perfect network would predict for a 5-frame clip of a synthetic drive: for every centre frame t
of the clip, the disparity of the left and the right view (as a fraction of the image width, the
network's unit) and the 3D scene flow of each left-view pixel's surface point to frames t+1 and t-1 (in
metres, in the camera frame of t, as ``SceneFlowOutput``). The sky, which has no depth, is clamped to
``DEPTH_MAX`` as the network's depth is. Used to score the self-supervised loss on the truth
(``studies/loss_oracle.py``, ``tests/test_loss_oracle_sceneflow.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mmsf.geometry import DEPTH_MAX
from mmsf.synth.render import FIRST_BOX, cast_rays, render_image
from mmsf.synth.scene import DriveScene, yaw_matrix


def exact_sceneflow(scene: DriveScene, frame: int, other: int, *, right: bool = False
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(H, W)`` (clamped to ``DEPTH_MAX``) of ``frame``'s view and the exact scene flow
    ``(3, H, W)`` of every pixel's point to ``other``: its position in the camera of ``other`` minus its
    position in the camera of ``frame``. Points on a box move rigidly with the box."""
    h, w, k = scene.height, scene.width, scene.k
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = u.ravel(), v.ravel()
    origin, yaw = scene.camera_pose(frame, right=right)
    hits = cast_rays(scene, frame, origin=origin, yaw=yaw, u=u, v=v, grid=(h, w))
    z = np.minimum(hits.depth.astype(np.float64), DEPTH_MAX)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], 1)
    cam = z[:, None] * rays
    world = origin + cam @ yaw_matrix(yaw).T
    for i, box in enumerate(scene.boxes):
        on = hits.surface == FIRST_BOX + i
        local = (world[on] - box.centres[frame]) @ yaw_matrix(float(box.yaws[frame]))
        world[on] = box.centres[other] + local @ yaw_matrix(float(box.yaws[other])).T
    origin_o, yaw_o = scene.camera_pose(other, right=right)
    cam_o = (world - origin_o) @ yaw_matrix(yaw_o)
    return z.reshape(h, w), (cam_o - cam).T.reshape(3, h, w)


@dataclass(frozen=True, eq=False)
class OracleClip:
    """One clip of ``T`` frames and its exact outputs for the ``T - 2`` centre frames, batch of one:
    images ``(1, T, 3, H, W)`` in [0, 1]; k ``(1, 3, 3)``; baseline ``(1,)`` m; disparities
    ``(1, T-2, 1, H, W)`` as a fraction of W; scene flows ``(1, T-2, 3, H, W)`` m."""

    left: torch.Tensor
    right: torch.Tensor
    k: torch.Tensor
    baseline: torch.Tensor
    disparity: torch.Tensor
    disparity_right: torch.Tensor
    sceneflow_forward: torch.Tensor
    sceneflow_backward: torch.Tensor


def oracle_clip(scene: DriveScene, first: int, frames: int) -> OracleClip:
    """The clip of frames ``first .. first + frames - 1`` of ``scene`` with its exact outputs."""
    if frames < 3 or not 0 <= first <= scene.num_frames - frames:
        raise ValueError(f"a clip of {frames} frames from frame {first} needs frames >= 3 inside the "
                         f"drive's {scene.num_frames}")
    span = range(first, first + frames)

    def images(right: bool) -> torch.Tensor:
        stack = np.stack([render_image(scene, f, right=right) for f in span]).astype(np.float32) / 255
        return torch.from_numpy(stack).permute(0, 3, 1, 2)[None]

    fx, base, w = float(scene.k[0, 0]), float(scene.baseline), scene.width
    disp, disp_r, sf_f, sf_b = [], [], [], []
    for t in span[1:-1]:
        z, forward = exact_sceneflow(scene, t, t + 1)
        _, backward = exact_sceneflow(scene, t, t - 1)
        z_right, _ = exact_sceneflow(scene, t, t, right=True)
        disp.append(fx * base / z / w)
        disp_r.append(fx * base / z_right / w)
        sf_f.append(forward)
        sf_b.append(backward)

    def stack(maps: list[np.ndarray]) -> torch.Tensor:
        x = torch.tensor(np.stack(maps), dtype=torch.float32)[None]
        return x[:, :, None] if x.ndim == 4 else x

    return OracleClip(left=images(False), right=images(True),
                      k=torch.tensor(scene.k, dtype=torch.float32)[None],
                      baseline=torch.tensor([base], dtype=torch.float32), disparity=stack(disp),
                      disparity_right=stack(disp_r), sceneflow_forward=stack(sf_f),
                      sceneflow_backward=stack(sf_b))


def output_pyramid(x: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``(B, S, C, H, W)`` -> the network's ``levels`` output sizes, finest first (H / 2^l x W / 2^l),
    bilinear with aligned corners: how the exact maps of an ``OracleClip`` become a ``SceneFlowOutput``."""
    b, s, c, h, w = x.shape
    out = [x]
    for level in range(1, levels):
        size = (h // 2**level, w // 2**level)
        out.append(F.interpolate(x.flatten(0, 1), size=size, mode="bilinear", align_corners=True)
                   .reshape(b, s, c, *size))
    return out
