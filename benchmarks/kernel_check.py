"""Compiled compositing kernel against the pure-torch one on a trained model, old (a commit's tree) and new.

    python -m benchmarks kernel_check --config RUN/.../config.yml [--old 7119106] [--views 3] --out docs/results/X.json

For each side (each in a fresh process with its tree's reliable_depth first on the path): loads the trained model
(nerfstudio's eval_setup), renders `--views` training views with the compiled kernel and with the pure-torch kernel
(`RELIABLE_DEPTH_RASTER_KERNEL` toggled in one process, so both see the same Gaussians), and compares colour and
depth (largest absolute difference) and the gradients of an L1 photometric loss per parameter group (relative norm
of the difference, cosine). Real Gaussians of a real scene: a kernel biased where the unit tests' random scenes are
not would show here as a gradient direction off the torch kernel's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(job: dict) -> dict:
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    import reliable_depth

    _, pipeline, _, _ = eval_setup(Path(job["config"]), test_mode="test")
    model, views = pipeline.model, []
    for _ in range(job["views"]):
        camera, batch = pipeline.datamanager.next_train(0)
        out = {}
        for kernel in ("cpp", "torch"):
            os.environ["RELIABLE_DEPTH_RASTER_KERNEL"] = kernel
            model.zero_grad(set_to_none=True)
            o = model.get_outputs(camera)
            gt = batch["image"][..., :3].to(o["rgb"])
            gt = gt / 255.0 if gt.max() > 1.5 else gt  # uint8 images come as 0..255
            loss = (o["rgb"] - gt).abs().mean()
            loss.backward()
            grads = {n: p.grad.detach().clone() for n, p in model.gauss_params.items() if p.grad is not None}
            out[kernel] = (o["rgb"].detach(), o["depth"].detach(), float(loss), grads)
        (ca, da, la, ga), (cb, db, lb, gb) = out["cpp"], out["torch"]
        views.append(
            {
                "rgb_max_abs": float((ca - cb).abs().max()),
                "depth_max_abs": float((da - db).abs().max()),
                "loss": [la, lb],
                "grads": {
                    n: {
                        "rel": float((ga[n] - gb[n]).norm() / gb[n].norm().clamp_min(1e-30)),
                        "cos": float(torch.nn.functional.cosine_similarity(ga[n].flatten(), gb[n].flatten(), dim=0)),
                    }
                    for n in ga
                },
            }
        )
    os.environ.pop("RELIABLE_DEPTH_RASTER_KERNEL", None)
    return {"reliable_depth": str(Path(reliable_depth.__file__).parent), "gaussians": model.num_points, "views": views}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, help="a trained run's config.yml")
    ap.add_argument("--old", default="7119106", help="commit of the old side ('none': new side only)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--out", type=Path, help="JSON file")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "reliable_depth_cpu_step")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    # driver side only (an old tree's own benchmarks package comes first on its worker's path)
    from benchmarks.common import spawn_worker
    from benchmarks.cpu_step import old_tree

    if args.config is None or args.out is None:
        ap.error("--config and --out are required")
    if not args.config.is_file():
        ap.error(f"{args.config}: no such config.yml")
    trees = {"new": REPO}
    if args.old != "none":
        trees["old"] = old_tree(args.old, args.work)
    job = {"config": str(args.config.resolve()), "views": args.views}
    record = {"config": str(args.config), "old_commit": args.old, "sides": {}}
    for side, tree in trees.items():
        record["sides"][side] = spawn_worker(Path(__file__), job, tree, f"kernel_check {side}")
        for k, v in enumerate(record["sides"][side]["views"]):
            worst = max(v["grads"].values(), key=lambda g: g["rel"])
            print(f"{side} view {k}: colour max |d| {v['rgb_max_abs']:.2e}, depth {v['depth_max_abs']:.2e}, "
                  f"gradients: largest rel {worst['rel']:.1e}, smallest cos "
                  f"{min(g['cos'] for g in v['grads'].values()):.7f}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
