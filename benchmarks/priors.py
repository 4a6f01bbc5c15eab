"""Measure the depth priors on a KITTI sequence at full resolution (the numbers in docs/priors.md).

    python -m benchmarks priors --kitti-root ../shared/data/kitti_odom_sfnd --sequence 2011_09_26_sfnd \
        [--wild ../shared/models/pydnet_wild/optimized_pydnet++.tflite] --work /tmp/bench_priors --out docs/results

For each network: prior inference time per frame, then alignment in depth and disparity space (lsq and robust)
with MAE / AbsRel / RMSE against all LiDAR pixels and against 20 % held-out pixels, the time to align all frames
(reading and writing included), and the anchor-density table.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from reliable_depth.alignment import align_scene, anchor_density, prior_quality
from reliable_depth.data.kitti import SplitSpec, prepare_kitti
from reliable_depth.io import write_json
from reliable_depth.prior import PyDNetBackend, run_prior
from reliable_depth.report import markdown_table


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kitti-root", type=Path, required=True)
    parser.add_argument("--sequence", required=True)
    parser.add_argument("--wild", type=Path, default=None, help="PyDNet++ wild .tflite (research-only weights)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_priors"))
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    args = parser.parse_args()

    scene = args.work / "scene"
    if not (scene / "transforms.json").exists():
        prepare_kitti(args.kitti_root, args.sequence, scene, SplitSpec(subsample=1, test_every=10))
    networks = {"pydnet_kitti": None}
    if args.wild is not None:
        networks["pydnet_wild"] = args.wild
    results = {
        "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
        "scene": str(scene),
        "networks": {},
    }
    rows = []
    for name, ckpt in networks.items():
        backend = PyDNetBackend(ckpt)
        t = time.perf_counter()
        run = run_prior(scene, backend, name=name, overwrite=True)
        infer = (time.perf_counter() - t) / len(run.computed)
        entry = {"sense": backend.sense, "seconds_per_frame": infer, "fits": {}}
        for space in ("depth", "disparity"):
            for fit in ("lsq", "robust"):
                t = time.perf_counter()
                rec = align_scene(scene, prior=name, space=space, fit=fit, output=f"aligned_{name}_{space}_{fit}")
                seconds = time.perf_counter() - t
                q = prior_quality(scene, prior=name, space=space, fit=fit, holdout=0.2)["overall"]
                o = rec["overall"]
                entry["fits"][f"{space}/{fit}"] = {
                    **{k: o[k] for k in ("mae", "abs_rel", "rmse", "frames_ok")},
                    "heldout": {k: q[f"heldout_{k}"] for k in ("mae", "abs_rel", "rmse")},
                    "align_seconds": seconds,
                }
                rows.append(
                    {
                        "network": name,
                        "space": space,
                        "fit": fit,
                        "mae": o["mae"],
                        "abs_rel": o["abs_rel"],
                        "rmse": o["rmse"],
                        "heldout_mae": q["heldout_mae"],
                        "seconds": seconds,
                    }
                )
        entry["anchor_density"] = anchor_density(scene, prior=name)
        results["networks"][name] = entry
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "priors.json", results)
    print(
        markdown_table(
            rows,
            ["network", "space", "fit", "mae", "abs_rel", "rmse", "heldout_mae", "seconds"],
            digits={"mae": 2, "rmse": 2, "heldout_mae": 2, "seconds": 2},
        )
    )
    for name, entry in results["networks"].items():
        print(name, "anchor density:")
        print(
            markdown_table(
                entry["anchor_density"],
                ["anchors", "mean_anchors_per_frame", "mae", "mae_std"],
                digits={"mae": 2, "mae_std": 2, "mean_anchors_per_frame": 0},
            )
        )
    print(json.dumps({k: v["seconds_per_frame"] for k, v in results["networks"].items()}))
