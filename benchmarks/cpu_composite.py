"""The compiled CPU compositing alone, forward and backward, old (a commit's tree) against new (this checkout).

    python -m benchmarks cpu_composite [--old 7119106] [--size 621x187] [--repeats 9] [--rounds 3]

The inputs are those of a real training step: `cpu_step`'s recipe (splatfacto-masked, random init 10,000 Gaussians)
is trained to step FIRST_STEP + 5 by the new tree and the rasterization's compositing inputs of that step (2D means,
conics, RGB + depth colours, opacities, radii, depths) are saved once to WORK/composite_inputs_<size>.pt. Each side
then times `composite_tiles` forward, and forward + backward (fixed random output gradients), in a fresh process,
old and new alternating round by round; each side also reports a digest of its outputs and gradients, so a change
that moves them shows. The compositing is most of a CPU step at 621x187 (docs/benchmarks.md, "Where a step goes").
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import spawn_worker

REPO = Path(__file__).resolve().parents[1]


def capture(path: Path, size: str, work: Path, init: str = "random10k") -> None:
    """Train the cpu_step recipe to its first timed step and save the compositing inputs of the next one."""
    import torch

    import reliable_depth.rasterizer as R
    from benchmarks.common import run_iteration
    from benchmarks.cpu_step import FIRST_STEP, SIZES, build_scene, make_trainer

    scene = build_scene(work / f"scene_ds{SIZES[size]}", SIZES[size])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = make_trainer(scene, init, Path(tmp) / "run")
        for i in range(5):
            run_iteration(trainer, FIRST_STEP + i)
        seen = {}
        original = R.composite_tiles

        def spy(means2d, conics, colors, opacities, radii, depths, width, height, tile_size=16, **kw):
            if not seen:
                seen.update(
                    means2d=means2d.detach().clone(), conics=conics.detach().clone(), colors=colors.detach().clone(),
                    opacities=opacities.detach().clone(), radii=radii.clone(), depths=depths.detach().clone(),
                    width=width, height=height, tile_size=tile_size,
                )  # fmt: skip
            return original(means2d, conics, colors, opacities, radii, depths, width, height, tile_size, **kw)

        R.composite_tiles = spy
        try:
            run_iteration(trainer, FIRST_STEP + 5)
        finally:
            R.composite_tiles = original
    torch.save(seen, path)


def worker(job: dict) -> dict:
    import hashlib

    import torch

    import reliable_depth.rasterizer as R

    x = torch.load(job["inputs"])
    W, H, ts = x["width"], x["height"], x["tile_size"]
    leaves = [x[k].clone().requires_grad_() for k in ("means2d", "conics", "colors", "opacities")]
    gen = torch.Generator().manual_seed(0)
    v_c, v_a = torch.rand(H, W, x["colors"].shape[1], generator=gen), torch.rand(H, W, 1, generator=gen)

    def fwd():
        return R.composite_tiles(*leaves, x["radii"], x["depths"], W, H, ts, kernel="cpp")

    def fwd_bwd():
        for t in leaves:
            t.grad = None
        torch.autograd.backward(fwd(), (v_c, v_a))

    out = {}
    for name, fn in (("forward", fwd), ("forward_backward", fwd_bwd)):
        fn()
        times = []
        for _ in range(job["repeats"]):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        out[name + "_ms"] = 1000 * statistics.median(times)
        out[name + "_ms_min"] = 1000 * min(times)
    rc, ra = fwd()
    fwd_bwd()
    digest = hashlib.sha256()
    for t in (rc, ra, *(leaf.grad for leaf in leaves)):
        digest.update(t.detach().contiguous().numpy().tobytes())
    out["digest"] = digest.hexdigest()[:16]
    torch.save({"colors": rc.detach(), "alphas": ra.detach(), "grads": [leaf.grad for leaf in leaves]}, job["dump"])
    out["threads"] = torch.get_num_threads()
    return out


def spawn(job: dict, tree: Path) -> dict:
    return spawn_worker(Path(__file__), job, tree, job["side"])


def compare(old: Path, new: Path) -> dict:
    """Largest differences of the new outputs and gradients from the old, relative to each tensor's scale."""
    import torch

    a, b = torch.load(old), torch.load(new)
    pairs = [("colors", a["colors"], b["colors"]), ("alphas", a["alphas"], b["alphas"])]
    pairs += [
        (f"grad_{n}", x, y) for n, x, y in zip(("means2d", "conics", "colors", "opacities"), a["grads"], b["grads"])
    ]
    return {n: float((x - y).abs().max() / x.abs().max().clamp(min=1e-30)) for n, x, y in pairs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="/work/wt-base", help="the old side's tree (a checkout of the baseline commit)")
    ap.add_argument("--size", default="621x187")
    ap.add_argument("--init", default="random10k", help="cpu_step's init: random10k, or lidar60k (small Gaussians)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "reliable_depth_cpu_step")
    ap.add_argument("--out", type=Path, help="write the records as JSON here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    suffix = "" if args.init == "random10k" else f"_{args.init}"
    inputs = args.work / f"composite_inputs_{args.size}{suffix}.pt"
    if not inputs.exists():
        args.work.mkdir(parents=True, exist_ok=True)
        capture(inputs, args.size, args.work, args.init)
    trees = {"old": Path(args.old), "new": REPO}
    records = []
    for r in range(args.rounds):
        for side in ("old", "new") if r % 2 == 0 else ("new", "old"):
            job = {
                "side": side,
                "inputs": str(inputs),
                "repeats": args.repeats,
                "dump": str(args.work / f"dump_{side}.pt"),
            }
            rec = dict(spawn(job, trees[side]), side=side, round=r, load=os.getloadavg()[0])
            records.append(rec)
            print(json.dumps(rec), flush=True)
    summary = {}
    for side in trees:
        for key in ("forward_ms", "forward_backward_ms"):
            summary[f"{side}_{key}"] = statistics.median(x[key] for x in records if x["side"] == side)
    summary["ratio_forward"] = summary["old_forward_ms"] / summary["new_forward_ms"]
    summary["ratio_forward_backward"] = summary["old_forward_backward_ms"] / summary["new_forward_backward_ms"]
    summary["new_vs_old_max_rel_diff"] = compare(args.work / "dump_old.pt", args.work / "dump_new.pt")
    print(json.dumps(summary, indent=1))
    if args.out:
        args.out.write_text(json.dumps({"records": records, "summary": summary}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
