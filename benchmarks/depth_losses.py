"""Forward + backward time of each depth-loss form on one KITTI-sized render, through the model's own code.

    python -m benchmarks depth_losses [--width 1242 --height 375 --reps 30 --devices cpu cuda --json out.json]

Runs `SplatfactoMaskedModel.depth_loss` (the loss as training computes it: cached target and weights, the fused mse
node, the other forms through autograd) on random accumulated depth and alpha with a dense prior, a reliability mask
of about 90 % and 5 % invalid pixels; times loss + backward to accumulated depth and alpha (the rasterizer's backward
is the same for every form and is left out). Prints a table and JSON; CUDA is timed when available.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from types import SimpleNamespace

import torch

from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModel, SplatfactoMaskedModelConfig

VARIANTS = [
    ("mse", {}),
    ("mse", {"depth_trim": 0.05}),
    ("mse", {"depth_lambda_schedule": "exponential"}),
    ("l1", {}),
    ("inverse-l1", {}),
    ("log-l1", {}),
    ("inverse-l1", {"depth_trim": 0.05}),
    ("pearson", {}),
    ("pearson", {"depth_trim": 0.05}),
    ("patch-pearson", {}),
]


def fake_model(device: torch.device, form: str, options: dict) -> SimpleNamespace:
    """What depth_loss and depth_supervision read from the model, bound to the real methods."""
    cfg = SplatfactoMaskedModelConfig(depth_lambda=0.1, depth_loss=form, **options)
    model = SimpleNamespace(config=cfg, device=device, step=1000, kwargs={"metadata": {"dataparser_scale": 0.05}})
    model._get_downscale_factor = lambda: 1
    for name in ("depth_supervision", "depth_unit_factor", "current_depth_lambda"):
        setattr(model, name, getattr(SplatfactoMaskedModel, name).__get__(model))
    return model


def inputs(width: int, height: int, device: torch.device):
    g = torch.Generator().manual_seed(0)
    alpha = torch.rand(height, width, 1, generator=g) * 0.9 + 0.1
    acc = alpha * (torch.rand(height, width, 1, generator=g) * 3 + 0.1)
    target = torch.rand(height, width, 1, generator=g) * 3 + 0.1
    target[torch.rand(height, width, 1, generator=g) < 0.05] = 0.0  # invalid prior pixels
    batch = {"image_idx": 0, "depth_image": target, "reliability_mask": torch.rand(height, width, 1, generator=g) < 0.9}
    return acc.to(device).requires_grad_(True), alpha.to(device).requires_grad_(True), batch


def time_variant(device: torch.device, form: str, options: dict, width: int, height: int, reps: int) -> float:
    acc, alpha, batch = inputs(width, height, device)
    model = fake_model(device, form, options)
    outputs = {"accumulated_depth": acc, "accumulation": alpha}

    def step() -> None:
        loss = SplatfactoMaskedModel.depth_loss(model, outputs, batch)
        torch.autograd.grad(loss, (acc, alpha))

    times = []
    for r in range(reps + 3):  # the first builds the per-image cache, as the first epoch does
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if r >= 3:
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    devices = [d for d in args.devices if d != "cuda" or torch.cuda.is_available()]
    rows = []
    for form, options in VARIANTS:
        label = form + "".join(f" {k.removeprefix('depth_')}={v}" for k, v in options.items())
        row = {"form": form, "options": options, "label": label}
        for d in devices:
            row[f"{d}_ms"] = time_variant(torch.device(d), form, options, args.width, args.height, args.reps)
        rows.append(row)
    base = {d: rows[0][f"{d}_ms"] for d in devices}
    header = f"{'variant':<36}" + "".join(f"{d + ' ms':>12}{'x mse':>8}" for d in devices)
    print(f"depth loss forward + backward, {args.width}x{args.height}, median of {args.reps}")
    print(header)
    for row in rows:
        cells = "".join(f"{row[f'{d}_ms']:>12.2f}{row[f'{d}_ms'] / base[d]:>8.2f}" for d in devices)
        print(f"{row['label']:<36}{cells}")
    result = {
        "size": f"{args.width}x{args.height}",
        "reps": args.reps,
        "devices": devices,
        "torch": torch.__version__,
        "cuda_device": torch.cuda.get_device_name() if "cuda" in devices else None,
        "rows": rows,
    }
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
