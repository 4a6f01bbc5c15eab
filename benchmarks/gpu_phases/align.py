"""Phase align: unpack the packed scene and time the alignment of its PyDNet-KITTI prior (15 frames).
Keys: align_seconds_15_frames, align, prior_seconds_per_frame_cpu_2core."""

from __future__ import annotations

import time

import numpy as np

from benchmarks.gpu_phases.shared import Context, scene


def run(ctx: Context) -> None:
    from reliable_depth.alignment import align_scene

    folder = scene(ctx)
    t = time.perf_counter()
    record = align_scene(folder, prior="pydnet")
    ctx.record["align_seconds_15_frames"] = time.perf_counter() - t  # the name predates smoke scenes: frames below
    ctx.record["align"] = {k: record["overall"][k] for k in ("space", "mae", "abs_rel", "rmse", "frames_ok")}
    # PyDNet-KITTI ran on the CPU machine when the scene was packed (TFLite is a CPU runtime).
    ctx.record["prior_seconds_per_frame_cpu_2core"] = float(np.load(folder / "pydnet_raw.npz")["seconds_per_frame"])
    ctx.save()
