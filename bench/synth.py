"""Synthetic-world render speed: stereo frames per second at KITTI size and at a small size.

Target (issue): one 375x1242 stereo frame in well under 1 s on 2 cores. Prints, per size, stereo
frames/s for rendering alone and with PNG encoding (what ``mmsf synth`` does per frame), the exact
GT of one frame, and the ratio of the time per stereo frame to the 1 s target (< 1 = faster). The
renderer is single-threaded numpy, so its CPU time is what an idle core would take.

    .venv/bin/python bench/synth.py [--frames N]
"""

from __future__ import annotations

import argparse
import time

from mmsf.synth.render import render_image, scene_flow_ground_truth
from mmsf.synth.scene import make_drive_scene
from mmsf.synth.world import encode_png

TARGET_S = 1.0


def bench(height: int, width: int, frames: int) -> None:
    scene = make_drive_scene(
        seed=0, drive_index=1, num_frames=frames + 1, anchor_frames=(frames // 2,), height=height, width=width
    )
    render_image(scene, 0, right=False)  # warm caches (pixel grid)
    start, cpu = time.perf_counter(), time.process_time()
    images = [render_image(scene, f, right=r) for f in range(frames) for r in (False, True)]
    render_s = (time.perf_counter() - start) / frames
    render_cpu = (time.process_time() - cpu) / frames
    start = time.perf_counter()
    for image in images:
        encode_png(image, 3)
    encode_s = (time.perf_counter() - start) / frames
    start = time.perf_counter()
    scene_flow_ground_truth(scene, frames // 2)
    gt_s = time.perf_counter() - start
    total = render_s + encode_s
    print(
        f"{height}x{width}: render {1 / render_s:6.2f} stereo frames/s ({render_s * 1e3:6.1f} ms), "
        f"+PNG {1 / total:6.2f} frames/s ({total * 1e3:6.1f} ms) -> ratio to {TARGET_S:.0f} s target "
        f"{total / TARGET_S:.2f}; render CPU time {render_cpu * 1e3:.0f} ms/frame (wall > CPU: machine "
        f"busy); exact GT of one frame {gt_s * 1e3:.0f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5, help="stereo frames timed per size (default 5)")
    args = parser.parse_args()
    for height, width in ((375, 1242), (128, 416)):
        bench(height, width, args.frames)


if __name__ == "__main__":
    main()
