"""`figure`: the depth study's PSNR / AbsRel bars per loss form; an answer-kind study's paired PSNR differences with
their 95 % t-intervals per contrast and prior."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from experiments.study.records import stage_records
from experiments.study.report import GOAL_DB, answer_report
from experiments.study.selection import depth_selection
from experiments.study.spec import DEFAULT_METHOD
from experiments.study.sweeps import VALIDATION_STAGES
from reliable_depth.figures import pyplot, save_figure


def depth_figure(study: Dict, stage: str, results: Path, out: Path) -> None:
    """PSNR and AbsRel per loss form (its selected lambda) for RGB-only, global (tau 1) and masked runs of a stage."""
    plt = pyplot()
    recs = list(stage_records(stage, results).values())
    jobs = [r.result for r in recs]
    machine = recs[0].machine if recs else ""
    sel = depth_selection(results, study)
    forms = [v["name"] for v in study["stages"]["screen"]["variants"]]
    rgb = [r for r in jobs if r.variant is None]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    views = "validation" if stage in VALIDATION_STAGES else "test"
    picks = (
        ("global (tau 1)", lambda r: r.tau == 1.0),
        ("masked (fixed tau < 1)", lambda r: (r.tau or 1) < 1 and r.tau_setting != "auto"),
    )
    for ax, metric, name in zip(
        axes, ("psnr", "depth_abs_rel"), (f"PSNR (dB), {views} views", f"AbsRel, {views} views")
    ):
        width = 0.38
        for k, (label, pick) in enumerate(picks):
            vals = []
            for f in forms:
                rs = [r for r in jobs if r.variant == f and pick(r) and r.lam == sel["lambda"].get(f)]
                vals.append(np.mean([r.metrics[metric] for r in rs]) if rs else np.nan)
            ax.bar(np.arange(len(forms)) + (k - 0.5) * width, vals, width, label=label)
        if rgb:
            ax.axhline(np.mean([r.metrics[metric] for r in rgb]), color="k", ls="--", lw=1, label="RGB-only")
        ax.set_xticks(np.arange(len(forms)), [f"{f}\n\u03bb {sel['lambda'].get(f, float('nan')):g}" for f in forms])
        ax.tick_params(axis="x", labelsize=7)
        ax.set_ylabel(name)
        lo = np.nanmin([b.get_height() for b in ax.patches] + ([ax.lines[0].get_ydata()[0]] if ax.lines else []))
        ax.set_ylim(bottom=lo * 0.9 if metric == "psnr" else 0)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{study['name']}, stage {stage} ({machine or ''})", fontsize=9)
    save_figure(fig, out)


def answer_figure(study: Dict, results: Path, out: Path, seeds: Optional[Sequence[int]] = None) -> None:
    """Paired PSNR differences (mean and 95 % t-interval) per contrast and prior (and length)."""
    plt = pyplot()
    rep = answer_report(study, results, seeds)
    pairs = list(dict.fromkeys(p for entry in rep.values() for p in entry["pairs"]))
    names = [f"{a.label} - {b.label}" for a, b in pairs]
    fig, ax = plt.subplots(figsize=(max(11, 0.85 * len(names)), 4))
    width = 0.8 / max(len(rep), 1)
    for k, (prior, entry) in enumerate(rep.items()):
        ps = [entry["contrasts"].get(f"{n} (psnr)") for n in names]
        x = np.arange(len(names)) + (k - (len(rep) - 1) / 2) * width
        mean = [p["mean"] if p else np.nan for p in ps]
        err = [
            [p["mean"] - p["lo"] if p and p["lo"] is not None else 0 for p in ps],
            [p["hi"] - p["mean"] if p and p["hi"] is not None else 0 for p in ps],
        ]
        n = max((p["n"] for p in ps if p), default=0)
        ax.errorbar(x, mean, yerr=err, fmt="o", capsize=4, label=f"{prior} (n = {n} seeds unless marked)")
        for xi, p in zip(x, ps):
            if p and p["n"] < n and p["lo"] is not None:  # fewer seeds than the legend says
                ax.annotate(
                    f"n={p['n']}", (xi, p["lo"]), textcoords="offset points", xytext=(0, -10), fontsize=6, ha="center"
                )
    ax.axhline(0, color="k", lw=0.8)
    ax.axhline(GOAL_DB, color="grey", lw=0.8, ls="--", label=f"goal (+{GOAL_DB} dB)")
    # ticks name the contrast within its arm; the arm stands above its group, groups apart by a line
    arms = [a.arm for a, _ in pairs]
    ax.set_xticks(np.arange(len(names)), [f"{a.what}\n- {b.what}" for a, b in pairs], fontsize=7)
    for i, arm in enumerate(arms):
        if i == 0 or arm != arms[i - 1]:
            if i:
                ax.axvline(i - 0.5, color="grey", lw=0.5)
            ax.text(
                i - 0.5 + arms.count(arm) / 2, 1.01, arm, transform=ax.get_xaxis_transform(), ha="center", fontsize=8
            )
    ax.set_ylabel("paired PSNR difference (dB), test views")
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo - 0.1, hi + 0.25)  # room for the n= marks below and the legend above the bars
    ax.legend(fontsize=8, ncol=3, loc="upper center")
    fig.suptitle(f"{study['name']}: mean and 95 % t-interval of same-seed differences", fontsize=9)
    save_figure(fig, out)


def length_series(rep: Dict) -> Dict[str, Dict[tuple, Dict[int, Dict]]]:
    """Per arm, per (contrast, test set): the paired PSNR difference at each length (the report's sections); another
    backbone's arm (a stage's `method`) is a panel of its own, named by it."""
    out: Dict[str, Dict[tuple, Dict[int, Dict]]] = {}
    for entry in rep.values():
        method = entry.get("method", DEFAULT_METHOD)
        tag = "" if method == DEFAULT_METHOD else f" ({method})"
        for views, e in (("fold views", entry), ("between frames", entry.get("between"))):
            for a, b in (e or {}).get("pairs", []):
                p = e["contrasts"].get(f"{a.label} - {b.label} (psnr)")
                if p is not None and b.kind not in ("high", "random"):
                    out.setdefault(a.arm + tag, {}).setdefault((f"{a.what} - {b.what}", views), {})[entry["iters"]] = p
    return out


def length_figure(study: Dict, results: Path, out: Path, seeds: Optional[Sequence[int]] = None) -> None:
    """The paired PSNR differences (masked - its global run, masked - RGB-only, global - RGB-only: mean and 95 %
    t-interval over (fold, seed) pairs) against the number of iterations, one panel per arm; the fold views solid,
    the between frames dashed."""
    plt = pyplot()
    series = length_series(answer_report(study, results, seeds))
    lengths = sorted({n for arm in series.values() for points in arm.values() for n in points})
    whats = sorted({what for arm in series.values() for what, _ in arm})
    fig, axes = plt.subplots(1, max(len(series), 1), figsize=(4.2 * max(len(series), 1), 5), sharey=True, squeeze=False)
    for ax, (arm, lines) in zip(axes[0], series.items()):
        for k, ((what, views), points) in enumerate(sorted(lines.items())):
            xs = sorted(points)
            shift = 1 + 0.04 * (k - (len(lines) - 1) / 2)  # apart on the log axis, so the intervals do not overlap
            mean = [points[x]["mean"] for x in xs]
            err = [
                [points[x]["mean"] - points[x]["lo"] if points[x]["lo"] is not None else 0 for x in xs],
                [points[x]["hi"] - points[x]["mean"] if points[x]["hi"] is not None else 0 for x in xs],
            ]
            style = "o-" if views == "fold views" else "s--"
            color = f"C{whats.index(what)}"
            ax.errorbar([x * shift for x in xs], mean, yerr=err, fmt=style, color=color, capsize=3, ms=4,
                        label=f"{what} ({views})")  # fmt: skip
        ax.axhline(0, color="k", lw=0.8)
        ax.axhline(GOAL_DB, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xticks(lengths, [f"{n:,}" for n in lengths])
        ax.minorticks_off()
        ax.set_title(arm, fontsize=9)
        ax.set_xlabel("iterations")
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.14))  # below the panel: never over a bar
    axes[0][0].set_ylabel("paired PSNR difference (dB)")
    n = max((p["n"] for arm in series.values() for pts in arm.values() for p in pts.values()), default=0)
    fig.suptitle(f"{study['name']}: mean and 95 % t-interval of same (fold, seed) differences (n <= {n})", fontsize=9)
    save_figure(fig, out)
