"""Tables (Markdown + CSV) for every stage's results, and the reports that gather them with their figures
(reliable_depth/figures.py).

Tables follow the layout of the paper's tables. Missing numbers print as n/a, never as 0.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from reliable_depth.io import write_text
from reliable_depth.paper import PAPER_TAU
from reliable_depth.results import BEST, METRIC_HEADERS, METRICS, aggregate, collect_results, same


def fmt(value, digits: int = 3, sci: bool = False) -> str:
    """A table cell: n/a for missing values; `sci` keeps tiny values (p-values) readable as 3.6e-51."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, float):
        if sci and value != 0 and abs(value) < 0.5 * 10**-digits:
            return f"{value:.1e}"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(
    rows: Sequence[Dict],
    columns: Sequence[str],
    headers: Optional[Sequence[str]] = None,
    digits: Optional[Dict[str, int]] = None,
    bold_best: Optional[Dict[str, str]] = None,
    sci: Sequence[str] = (),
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
            text = fmt(r.get(c), digits.get(c, 3), sci=c in sci)
            if c in best and isinstance(r.get(c), (int, float)) and math.isclose(r[c], best[c], rel_tol=1e-9):
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(rows: Sequence[Dict], columns: Sequence[str], stem: Path, **markdown_kwargs) -> str:
    """Write STEM.md and STEM.csv; returns the Markdown."""
    stem = Path(stem)
    md = markdown_table(rows, columns, **markdown_kwargs)
    write_text(stem.with_suffix(".md"), md)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in columns})
    write_text(stem.with_suffix(".csv"), buf.getvalue())
    return md


def prior_report(
    scene: Path, output: Path, prior: Optional[str] = None, space=None, fit="lsq", holdout=0.2, seed=0, panels: int = 4
) -> Dict:
    """Prior quality vs LiDAR: per-frame and overall tables, a scatter plot and colour-mapped depth panels."""
    from reliable_depth.alignment import prior_quality
    from reliable_depth.figures import depth_panels, depth_scatter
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


MASK_TABLES = (
    # (title, stem, columns: (key, header, digits; None: as is), p-value columns printed as 3.6e-51 when tiny)
    (
        "Mask validation (aligned prior vs LiDAR inside / outside the mask)",
        "mask_validation",
        (("tau", "tau", 2), ("mae_io", "MAE in / out (m)", None), ("absrel_io", "AbsRel in / out", None),
         ("ratio", "ratio", 2)),
    ),
    (
        "Mask significance",
        "mask_significance",
        (("tau", "tau", 2), ("mask_pct", "mask %", 1), ("n_inside", "n inside", None),
         ("n_outside", "n outside", None), ("cohens_d", "Cohen's d", 2), ("mann_whitney_p", "Mann-Whitney p", 3),
         ("welch_p", "Welch p", 3), ("wilcoxon_p", "Wilcoxon p (frame)", 3), ("paired_t_p", "paired t p (frame)", 3)),
    ),
    (
        "Mask validity (RMSE inside vs outside)",
        "mask_validity",
        (("tau", "tau", 2), ("rmse_in", "inside RMSE (m)", 2), ("rmse_out", "outside RMSE (m)", 2)),
    ),
    (
        "Photometric mask vs static DIM proxy at matched pixel fraction",
        "dim_comparison",
        (("mask", "mask", None), ("threshold", "threshold", None), ("frac_pct", "frac. %", 1),
         ("mae_io", "MAE in / out (m)", None), ("ratio", "ratio", 2), ("paired_t_p", "p (frame)", 3)),
    ),
)  # fmt: skip
"""The paper's four mask tables: the first three over the taus, the last over the DIM comparison."""
P_VALUES = ("mann_whitney_p", "welch_p", "wilcoxon_p", "paired_t_p")


def mask_validation_tables(result: Dict, output: Path) -> str:
    """The paper's mask-validation, mask-significance, mask-validity and DIM-comparison tables."""
    output = Path(output)
    taus = [
        dict(
            r,
            mae_io=f"{fmt(r['mae_in'], 2)} / {fmt(r['mae_out'], 2)}",
            absrel_io=f"{fmt(r['abs_rel_in'])} / {fmt(r['abs_rel_out'])}",
            mask_pct=_pct(r["mask_fraction"]),
        )
        for r in result["taus"]
    ]
    dim = [
        dict(r, frac_pct=_pct(r["fraction"]), mae_io=f"{fmt(r['mae_in'], 2)} / {fmt(r['mae_out'], 2)}")
        for r in result["dim_comparison"]
    ]
    parts = [f"Split: {result['split']} ({result['frames']} frames), mask set {result['mask']}\n"]
    for i, (title, stem, columns) in enumerate(MASK_TABLES):
        keys = [c[0] for c in columns]
        digits = {key: d for key, _, d in columns if d is not None}
        parts.append(("\n" if i else "") + f"{title}\n")
        parts.append(
            write_table(
                dim if stem == "dim_comparison" else taus,
                keys,
                output / stem,
                headers=[c[1] for c in columns],
                digits=digits,
                sci=tuple(k for k in keys if k in P_VALUES and stem == "mask_significance"),
            )
        )
    return "".join(parts)


# ---------------------------------------------------------------------------------------------------------------
# Experiment reports: tables and figures over a folder of runs (each run folder holds a result.json).


def compact_rows(results: List[Dict], scene: str, method: str) -> List[Dict]:
    """RGB-only, then per tau the lambda with the best PSNR (the paper's compact summary), global (tau 1) last."""
    rs = [r for r in results if r["scene"] == scene and r["method"] == method]
    rows = []
    rgb = aggregate(rs, mask_kind=None)
    if rgb:
        rows.append({"tau": "RGB-only", "lambda": 0.0, **rgb})
    taus = sorted({r["tau"] for r in rs if r.get("mask_kind") == "low" and r["tau"] is not None})
    for tau in [t for t in taus if t < 1] + [t for t in taus if t >= 1]:
        cands = [
            aggregate(rs, mask_kind="low", tau=tau, **{"lambda": lam})
            for lam in sorted({r["lambda"] for r in rs if r.get("mask_kind") == "low" and same(r["tau"], tau)})
        ]
        lams = sorted({r["lambda"] for r in rs if r.get("mask_kind") == "low" and same(r["tau"], tau)})
        best = max(zip(lams, cands), key=lambda lc: -math.inf if lc[1]["psnr"] is None else lc[1]["psnr"])
        label = f"{tau:.2f}" + (" (global)" if tau >= 1 else "")
        rows.append({"tau": label, "lambda": best[0], **best[1]})
    return rows


def metric_table(rows: List[Dict], first: List[str], headers: List[str], stem: Path) -> str:
    """Rows with the five metrics (mean ± std when several seeds), the best mean of each metric bold."""
    best = {}
    for m, how in BEST.items():
        vals = [r[m] for r in rows if r.get(m) is not None]
        best[m] = (max if how == "max" else min)(vals) if vals else None
    lines = ["| " + " | ".join([*headers, *METRIC_HEADERS]) + " |", "|" + "---|" * (len(first) + len(METRICS))]
    for r in rows:
        cells = [fmt(r.get(k), 2) if isinstance(r.get(k), float) else fmt(r.get(k)) for k in first]
        for m in METRICS:
            text = fmt(r.get(m))
            if r.get(f"{m}_std") is not None:
                text += f" ± {fmt(r[f'{m}_std'])}"
            is_best = r.get(m) is not None and math.isclose(r[m], best[m], rel_tol=1e-9)
            cells.append(f"**{text}**" if is_best else text)
        lines.append("| " + " | ".join(cells) + " |")
    md = "\n".join(lines) + "\n"
    write_text(Path(stem).with_suffix(".md"), md)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow([*first, *METRICS, *[f"{m}_std" for m in METRICS], "n_seeds"])
    for r in rows:
        writer.writerow(
            [r.get(k) for k in first]
            + [r.get(m) for m in METRICS]
            + [r.get(f"{m}_std") for m in METRICS]
            + [r.get("n_seeds")]
        )
    write_text(Path(stem).with_suffix(".csv"), buf.getvalue())
    return md


def ablation_rows(results: List[Dict], scene: str, method: str, tau: float, lam: float) -> List[Dict]:
    rs = [
        r
        for r in results
        if r["scene"] == scene
        and r["method"] == method
        and r["tau"] is not None
        and same(r["tau"], tau)
        and same(r["lambda"], lam)
    ]
    rows = []
    for kind, label in (("high", "High-error"), ("random", "Random"), ("low", "Low-error (ours)")):
        agg = aggregate(rs, mask_kind=kind)
        if agg:
            rows.append({"mask": label, **agg})
    return rows


def validation_tables(folder: Path, output: Optional[Path] = None) -> Optional[str]:
    """The mask-validation tables of a protocol run's validation stage (FOLDER/validation.json), written to
    `output` (default: beside it); None when the stage was n/a (no ground-truth depth)."""
    from reliable_depth.io import read_json

    result = read_json(Path(folder) / "validation.json")
    if result.get("status") == "n/a":
        return None
    return mask_validation_tables(result, Path(output or folder))


def experiment_report(
    runs: Path,
    output: Path,
    ablation_tau: float = PAPER_TAU,
    ablation_lambda: Optional[float] = None,
    masked_tau: float = PAPER_TAU,
) -> Dict[str, str]:
    """Every table and figure for the runs under `runs`; returns the Markdown of each table by name."""

    from reliable_depth.figures import mask_overlays, psnr_heatmap, psnr_vs_lambda, qualitative_grid

    output = Path(output)
    results = collect_results(runs)
    if not results:
        raise ValueError(f"{runs}: no result.json found")
    tables: Dict[str, str] = {}
    pairs = sorted({(r["scene"], r["method"]) for r in results})
    lam_default = ablation_lambda
    if lam_default is None:
        masked = [r["lambda"] for r in results if r.get("mask_kind") in ("high", "random")]
        lam_default = masked[0] if masked else 0.1
    for scene, method in pairs:
        tag = f"{scene}_{method}"
        rows = compact_rows(results, scene, method)
        if rows:
            tables[f"compact_{tag}"] = metric_table(
                rows, ["tau", "lambda"], ["tau", "lambda"], output / f"compact_{tag}"
            )
        ab = ablation_rows(results, scene, method, ablation_tau, lam_default)
        if len(ab) > 1:
            tables[f"ablation_{tag}"] = metric_table(ab, ["mask"], ["Mask"], output / f"ablation_{tag}")
        psnr_vs_lambda(results, scene, method, output / f"psnr_vs_lambda_{tag}.png")
        psnr_heatmap(results, scene, method, output / f"psnr_heatmap_{tag}.png")
        qualitative_grid(results, scene, method, output / f"qualitative_{tag}.png")
    for method in sorted({m for _, m in pairs}):
        multi = []
        for scene in sorted({s for s, m in pairs if m == method}):
            rs = [r for r in results if r["scene"] == scene and r["method"] == method]
            for label, match in (
                ("RGB-only", {"mask_kind": None}),
                ("Global (tau=1.0)", {"mask_kind": "low", "tau": 1.0, "lambda": lam_default}),
                (f"Masked (tau={masked_tau:g})", {"mask_kind": "low", "tau": masked_tau, "lambda": lam_default}),
            ):
                agg = aggregate(rs, **match)
                if agg:
                    multi.append({"seq": scene, "run": label, **agg})
        if multi:
            tables[f"multi_sequence_{method}"] = metric_table(
                multi, ["seq", "run"], ["Seq", "Method"], output / f"multi_sequence_{method}"
            )
    for path in sorted(Path(runs).rglob("validation/validation.json")):
        name = path.parent.parent.name
        md = validation_tables(path.parent, output / "validation" / name)
        if md:
            tables[f"mask_validation:{name}"] = md
    for path in sorted(Path(runs).rglob("anchor_density.md")):
        tables[f"anchor_density:{path.parent.parent.name}"] = path.read_text()
    auto = auto_tau_table(Path(runs), results, output)
    if auto:
        tables["auto_tau"] = auto
    mask_overlays(results, output / "mask_overlays.png")
    write_text(
        output / "report.md", "# reliable-depth report\n\n" + "\n".join(f"## {k}\n\n{v}" for k, v in tables.items())
    )
    return tables


def auto_tau_table(runs: Path, results: List[Dict], output: Path) -> str:
    """For pipeline runs with --tau auto: the criterion over the tau grid, the chosen tau, and the tau that the
    grid search over trained models found best by PSNR (when the runs hold that grid)."""
    from reliable_depth.io import read_json

    parts = []
    for path in sorted(Path(runs).rglob("summary.json")):
        summary = read_json(path)
        auto = summary.get("auto_tau")
        if not auto:
            continue
        rows = [{**r, "chosen": "<- auto" if same(r["tau"], auto["tau"]) else ""} for r in auto["grid"]]
        md = markdown_table(
            rows,
            ["tau", "mask_fraction", "mae_in", "mae_out", "ratio", "chosen"],
            headers=["tau", "coverage", "MAE in (m)", "MAE out (m)", "ratio", ""],
            digits={"tau": 2, "mae_in": 2, "mae_out": 2, "ratio": 3},
        )
        settings = summary["settings"]
        data = str(Path(settings["data"]).resolve())
        meta_scene = [r["scene"] for r in results if r.get("scene_path") == data]
        grid = compact_rows(results, meta_scene[0], settings["train"]["method"]) if meta_scene else []
        scored = [r for r in grid if r["tau"] != "RGB-only" and r.get("psnr") is not None]
        best = max(scored, key=lambda r: r["psnr"]) if scored else None
        note = (
            f"auto tau = {auto['tau']:g} ({auto['criterion']}); grid search over trained models: best PSNR at tau "
            f"{best['tau']} ({fmt(best['psnr'])} dB)"
            if best
            else f"auto tau = {auto['tau']:g} ({auto['criterion']}); no tau grid of trained models in these runs"
        )
        parts.append(f"{path.parent.name}: {note}\n\n{md}")
    text = "\n".join(parts)
    if text:
        write_text(Path(output) / "auto_tau.md", text)
    return text
