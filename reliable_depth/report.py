"""Tables (Markdown + CSV) and figures (PNG) for every stage's results.

Tables follow the layout of the paper's tables. Missing numbers print as n/a, never as 0.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from reliable_depth.io import atomic_path


def fmt(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, float):
        if value != 0 and abs(value) < 0.5 * 10**-digits:  # e.g. p-values: keep the magnitude visible
            return f"{value:.1e}"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(
    rows: Sequence[Dict],
    columns: Sequence[str],
    headers: Optional[Sequence[str]] = None,
    digits: Optional[Dict[str, int]] = None,
    bold_best: Optional[Dict[str, str]] = None,
) -> str:
    """A Markdown table; `bold_best` maps a column to "max" or "min" to bold its best value."""
    digits = digits or {}
    best = {}
    for col, how in (bold_best or {}).items():
        vals = [r.get(col) for r in rows if isinstance(r.get(col), (int, float)) and math.isfinite(r.get(col))]
        if vals:
            best[col] = max(vals) if how == "max" else min(vals)
    lines = ["| " + " | ".join(headers or columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = []
        for c in columns:
            text = fmt(r.get(c), digits.get(c, 3))
            if c in best and r.get(c) == best[c]:
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(rows: Sequence[Dict], columns: Sequence[str], stem: Path, **markdown_kwargs) -> str:
    """Write STEM.md and STEM.csv; returns the Markdown."""
    stem = Path(stem)
    md = markdown_table(rows, columns, **markdown_kwargs)
    with atomic_path(stem.with_suffix(".md")) as tmp:
        tmp.write_text(md)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in columns})
    with atomic_path(stem.with_suffix(".csv")) as tmp:
        tmp.write_text(buf.getvalue())
    return md


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    _pyplot().close(fig)


def depth_scatter(pred: np.ndarray, gt: np.ndarray, path: Path, title: str, max_depth: float = 80.0) -> None:
    """2-D histogram of prior vs LiDAR depth over all valid pixels, with the identity line."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.hist2d(gt, pred, bins=120, range=[[0, max_depth], [0, max_depth]], cmap="magma", cmin=1, norm="log")
    ax.plot([0, max_depth], [0, max_depth], "c--", lw=1)
    ax.set_xlabel("LiDAR depth (m)")
    ax.set_ylabel("aligned prior depth (m)")
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)


def depth_panels(
    images: List[np.ndarray],
    lidar: List[np.ndarray],
    prior: List[np.ndarray],
    names,
    path: Path,
    max_depth: float = 80.0,
) -> None:
    """Rows of image | LiDAR depth | aligned prior, one colour scale (inverse depth, near = bright)."""
    plt = _pyplot()
    n = len(images)
    fig, axes = plt.subplots(n, 3, figsize=(15, 1.6 * n + 0.6), squeeze=False)
    for i in range(n):
        axes[i, 0].imshow(images[i])
        lid = np.where(lidar[i] > 0, 1.0 / np.maximum(lidar[i], 1e-3), np.nan)
        axes[i, 1].imshow(np.zeros_like(lidar[i]), cmap="gray", vmin=0, vmax=1)
        axes[i, 1].imshow(lid, cmap="turbo", vmin=1 / max_depth, vmax=0.25, interpolation="nearest")
        pri = np.where(prior[i] > 0, 1.0 / np.maximum(prior[i], 1e-3), np.nan)
        axes[i, 2].imshow(pri, cmap="turbo", vmin=1 / max_depth, vmax=0.25)
        axes[i, 0].set_ylabel(names[i], fontsize=8)
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax, t in zip(axes[0], ["image", "LiDAR (1/d)", "aligned prior (1/d)"]):
        ax.set_title(t, fontsize=9)
    save_figure(fig, path)


def prior_report(
    scene: Path, output: Path, prior: Optional[str] = None, space=None, fit="lsq", holdout=0.2, seed=0, panels: int = 4
) -> Dict:
    """Prior quality vs LiDAR: per-frame and overall tables, a scatter plot and colour-mapped depth panels."""
    from reliable_depth.alignment import prior_quality
    from reliable_depth.io import read_image, write_json
    from reliable_depth.prior import scene_images

    output = Path(output)
    q = prior_quality(scene, prior, space, fit, holdout, seed)
    cols = ["frame", "status", "n_anchors", "mae", "abs_rel", "rmse", "heldout_mae", "heldout_abs_rel", "heldout_rmse"]
    write_table(q["frames"], cols, output / "prior_quality_frames", digits={"abs_rel": 3})
    o = q["overall"]
    overall_rows = [
        {"pixels": "fitted anchors (all)", "mae": o["mae"], "abs_rel": o["abs_rel"], "rmse": o["rmse"], "n": o["n"]},
        {
            "pixels": f"held out ({holdout:.0%})",
            "mae": o["heldout_mae"],
            "abs_rel": o["heldout_abs_rel"],
            "rmse": o["heldout_rmse"],
            "n": o["heldout_n"],
        },
    ]
    md = write_table(
        overall_rows,
        ["pixels", "mae", "abs_rel", "rmse", "n"],
        output / "prior_quality",
        headers=["scored on", "MAE (m)", "AbsRel", "RMSE (m)", "pixels"],
    )
    pred = np.concatenate([m[a > 0] for m, a in zip(q["maps"], q["anchors"])])
    gt = np.concatenate([a[a > 0] for a in q["anchors"]])
    keep = pred > 0
    depth_scatter(
        pred[keep],
        gt[keep],
        output / "prior_vs_lidar.png",
        f"{o['backend']} aligned in {o['space']} space ({o['fit']}): MAE {o['mae']:.2f} m",
    )
    images = {p.stem: p for p in scene_images(scene)}
    pick = np.linspace(0, len(q["stems"]) - 1, min(panels, len(q["stems"]))).astype(int)
    depth_panels(
        [read_image(images[q["stems"][i]]) for i in pick],
        [q["anchors"][i] for i in pick],
        [q["maps"][i] for i in pick],
        [q["stems"][i] for i in pick],
        output / "prior_depth_panels.png",
    )
    write_json(output / "prior_quality.json", {"overall": o, "frames": q["frames"]})
    return {"overall": o, "markdown": md}


def anchor_density_report(rows: List[Dict], output: Path) -> str:
    """The paper's anchor-density table (alignment MAE vs anchors per frame)."""
    return write_table(
        rows,
        ["anchors", "mean_anchors_per_frame", "mae", "mae_std", "seeds", "failed_frames"],
        Path(output) / "anchor_density",
        headers=["anchors/frame", "mean used", "MAE (m)", "std over seeds", "seeds", "failed frames"],
        digits={"mean_anchors_per_frame": 0, "mae": 2, "mae_std": 2},
    )


def _pct(v):
    return None if v is None or not math.isfinite(v) else 100.0 * v


def mask_validation_tables(result: Dict, output: Path) -> str:
    """The paper's mask-validation, mask-significance, mask-validity and DIM-comparison tables."""
    output = Path(output)
    rows = [
        dict(
            r,
            mae_io=f"{fmt(r['mae_in'], 2)} / {fmt(r['mae_out'], 2)}",
            absrel_io=f"{fmt(r['abs_rel_in'])} / {fmt(r['abs_rel_out'])}",
            mask_pct=_pct(r["mask_fraction"]),
        )
        for r in result["taus"]
    ]
    parts = [f"Split: {result['split']} ({result['frames']} frames), mask set {result['mask']}\n"]
    parts.append("Mask validation (aligned prior vs LiDAR inside / outside the mask)\n")
    parts.append(
        write_table(
            rows,
            ["tau", "mae_io", "absrel_io", "ratio"],
            output / "mask_validation",
            headers=["tau", "MAE in / out (m)", "AbsRel in / out", "ratio"],
            digits={"tau": 2, "ratio": 2},
        )
    )
    parts.append("\nMask significance\n")
    parts.append(
        write_table(
            rows,
            [
                "tau",
                "mask_pct",
                "n_inside",
                "n_outside",
                "cohens_d",
                "mann_whitney_p",
                "welch_p",
                "wilcoxon_p",
                "paired_t_p",
            ],
            output / "mask_significance",
            headers=[
                "tau",
                "mask %",
                "n inside",
                "n outside",
                "Cohen's d",
                "Mann-Whitney p",
                "Welch p",
                "Wilcoxon p (frame)",
                "paired t p (frame)",
            ],
            digits={
                "tau": 2,
                "mask_pct": 1,
                "cohens_d": 2,
                "mann_whitney_p": 3,
                "welch_p": 3,
                "wilcoxon_p": 3,
                "paired_t_p": 3,
            },
        )
    )
    parts.append("\nMask validity (RMSE inside vs outside)\n")
    parts.append(
        write_table(
            rows,
            ["tau", "rmse_in", "rmse_out"],
            output / "mask_validity",
            headers=["tau", "inside RMSE (m)", "outside RMSE (m)"],
            digits={"tau": 2, "rmse_in": 2, "rmse_out": 2},
        )
    )
    cmp_rows = [
        dict(r, frac_pct=_pct(r["fraction"]), mae_io=f"{fmt(r['mae_in'], 2)} / {fmt(r['mae_out'], 2)}")
        for r in result["dim_comparison"]
    ]
    parts.append("\nPhotometric mask vs static DIM proxy at matched pixel fraction\n")
    parts.append(
        write_table(
            cmp_rows,
            ["mask", "threshold", "frac_pct", "mae_io", "ratio", "paired_t_p"],
            output / "dim_comparison",
            headers=["mask", "threshold", "frac. %", "MAE in / out (m)", "ratio", "p (frame)"],
            digits={"frac_pct": 1, "ratio": 2, "paired_t_p": 3},
        )
    )
    return "".join(parts)
