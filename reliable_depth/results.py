"""The records of trained models that the experiment report and its figures read: every RUN/**/result.json
(`collect_results`), and their mean and std over seeds for the runs that match some fields (`aggregate`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

METRICS = ("psnr", "ssim", "lpips", "depth_abs_rel", "depth_rmse")
METRIC_HEADERS = ("PSNR", "SSIM", "LPIPS", "AbsRel", "RMSE (m)")
BEST = {"psnr": "max", "ssim": "max", "lpips": "min", "depth_abs_rel": "min", "depth_rmse": "min"}


def collect_results(runs: Path) -> List[Dict]:
    from reliable_depth.io import read_json

    records = []
    for p in sorted(Path(runs).rglob("result.json")):
        r = read_json(p)
        # paths in a record are relative to its own folder (or absolute): resolve them for the reader
        r["scene_path"] = str((p.parent / r.get("scene_path", ".")).resolve())
        r["run"] = str((p.parent / r.get("run", ".")).resolve())
        records.append(r)
    return records


def _mean_std(values: List[Optional[float]]):
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return None, None
    return float(np.mean(vals)), (float(np.std(vals)) if len(vals) > 1 else None)


def aggregate(results: List[Dict], **match) -> Optional[Dict]:
    """Mean (and std over seeds) of the runs whose fields equal `match`; None when there are none."""
    sel = [r for r in results if all(same(r.get(k), v) for k, v in match.items())]
    if not sel:
        return None
    row = {"n_seeds": len(sel)}
    for m in METRICS:
        row[m], row[f"{m}_std"] = _mean_std([r["metrics"].get(m) for r in sel])
    return row


def same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return a == b
