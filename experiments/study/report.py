"""What `show` prints: the depth study's tables per stage; an answer-kind study's rows (mean ± std), paired
contrasts with 95 % t-intervals (pairs: same seed, or same (fold, seed)), the goal's verdict per masked row and the
selection's validation numbers.

A row is "RGB-only" or "ARM KIND": ARM "paper" for the paper's loss, else the loss form (so the rows of two recipes
stay apart); KIND "global" (tau 1), "tau T" (the fixed tau T of the low-error mask), "tau auto", or the ablation's
"high" / "random" (matched to the low-error mask of their tau).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from experiments.study.records import Record, stage_records
from experiments.study.selection import answer_selection, cell_mean, cells, depth_selection, own_fit_first
from experiments.study.spec import DEFAULT_METHOD
from reliable_depth.decode import to_plain

CONTRAST_METRICS = ("psnr", "ssim", "depth_abs_rel", "depth_rmse")
"""The paired contrasts of every row pair (the length plan's "test PSNR, SSIM and depth AbsRel / RMSE"); a metric
that no pair's records carry is left out."""
GOAL_DB = 0.3
"""Issue 23's goal: a masked row beats RGB-only and its own global run by >= this, each 95 % CI above 0, at no worse
mean AbsRel than the global run's."""
_ORDER = ("global", "tau", "auto", "high", "random")


@dataclass(frozen=True)
class Row:
    arm: Optional[str]
    """None: the shared RGB-only row."""
    kind: str = "RGB-only"
    tau: Optional[float] = None

    @property
    def what(self) -> str:
        if self.kind == "tau":
            return f"tau {self.tau:g}"
        return "tau auto" if self.kind == "auto" else self.kind

    @property
    def label(self) -> str:
        return self.what if self.arm is None else f"{self.arm} {self.what}"

    @classmethod
    def low_error(cls, arm: str, tau: float) -> "Row":
        """The row of the arm's low-error mask at a fixed tau: tau 1 is global supervision."""
        return cls(arm, "global") if tau == 1.0 else cls(arm, "tau", tau)

    def order(self) -> tuple:
        """RGB-only, then the paper's arm, then the others by name; in an arm global, fixed taus (largest first),
        tau auto, high, random."""
        if self.arm is None:
            return (0,)
        return (1, self.arm != "paper", self.arm, _ORDER.index(self.kind), -(self.tau or 0))


def row_of(r: Record, paper: str) -> Row:
    res = r.result
    if res.variant is None:
        return Row(None)
    arm = "paper" if res.variant == paper else res.variant
    if res.mask_kind in ("high", "random"):
        return Row(arm, res.mask_kind, res.tau)
    if res.tau_setting == "auto":
        return Row(arm, "auto")
    return Row.low_error(arm, res.tau)


def arm_contrasts(rows: Sequence[Row]) -> List[Tuple[Row, Row]]:
    """Per arm (in row order): each masked row - its global run, each masked row - RGB-only, global - RGB-only; the
    matched-ratio ablation: the low-error mask - the high-error and the random mask of the same tau."""
    present, out = set(rows), []
    for arm in dict.fromkeys(r.arm for r in sorted(rows, key=Row.order) if r.arm):
        mine = sorted((r for r in rows if r.arm == arm), key=Row.order)
        masked = [r for r in mine if r.kind in ("tau", "auto")]
        glob, rgb = Row(arm, "global"), Row(None)
        pairs = [(m, glob) for m in masked] + [(m, rgb) for m in masked] + [(glob, rgb)]
        pairs += [(Row(arm, "tau", r.tau), r) for r in mine if r.kind in ("high", "random")]
        out += [(a, b) for a, b in pairs if a in present and b in present]
    return out


def t_interval(diffs, level: float = 0.95) -> Dict:
    """Mean, std and the two-sided t-interval of the mean of paired differences (scipy.stats.t, n - 1 dof)."""
    from scipy.stats import t

    d = np.asarray(diffs, float)
    n = d.size
    out = {"n": int(n), "mean": float(d.mean()) if n else float("nan"), "std": float("nan"), "lo": None, "hi": None}
    if n >= 2:
        sd = float(d.std(ddof=1))
        half = float(t.ppf(0.5 + level / 2, n - 1)) * sd / np.sqrt(n)
        out.update(std=sd, lo=out["mean"] - half, hi=out["mean"] + half)
    return out


def paired(a: Dict, b: Dict, level: float = 0.95) -> Dict:
    """a - b over the units both have (a seed, or a (fold, seed): the same RGB-only model, the same mask), with its
    t-interval; `seeds` lists the units."""
    units = sorted(set(a) & set(b))
    diffs = [a[u] - b[u] for u in units]
    return {**t_interval(diffs, level), "seeds": units, "per_seed": diffs}


def test_records(study: Dict, results: Path, seeds: Optional[Sequence[int]] = None):
    """The report stages' records by key, and per (prior, length, method) the jobs trained again under other code."""
    jobs: Dict[str, Record] = {}
    twins: Dict[tuple, list] = {}
    for stage, spec in study["stages"].items():
        if spec.get("views") == "test":
            for key, r in stage_records(stage, [results]).items():
                if key in jobs and jobs[key].result.code != r.result.code:  # one job, trained again by other code
                    twins.setdefault((r.arm["prior"], r.result.iters, r.result.method), []).append((jobs[key], r))
                jobs[key] = r
    if seeds is not None:
        jobs = {k: r for k, r in jobs.items() if r.result.seed in set(seeds)}
    return jobs, twins


def answer_report(study: Dict, results: Path, seeds: Optional[Sequence[int]] = None) -> Dict:
    """Rows (mean +- std per metric) and paired contrasts (95 % t-intervals) per prior (and length, where the study
    has several: shortest first), from the report stages; `seeds`: only these (e.g. the pre-registered 0-4 beside
    all 10). A backbone other than Splatfacto (a stage's `method`) has entries of its own, named by it (its rows
    never pool with Splatfacto's). Where the records have them, each entry also holds the same on the between
    frames (`between`) and the diagnostics per row (`diagnostics`)."""
    jobs, twins = test_records(study, results, seeds)
    groups: Dict[tuple, Dict[Row, Dict]] = {}
    for r in jobs.values():
        rows = groups.setdefault((r.arm["prior"], r.result.iters, r.result.method), {})
        rows.setdefault(row_of(r, study.get("paper", {}).get("name")), {})[r.unit] = r
    several = len({n for _, n, _ in groups}) > 1
    priors = list(study.get("priors", {}))
    report: Dict = {}

    def order(g):
        prior, iters, method = g[0]
        return (_index(priors, prior), method != DEFAULT_METHOD, method, iters)

    for (prior, iters, method), rows in sorted(groups.items(), key=order):
        entry = report_entry(rows, twins.get((prior, iters, method), []))
        models = [r for recs in rows.values() for r in recs.values()]
        if any(r.between for r in models):
            entry["between"] = report_entry(rows, [], "between")
        if any(r.diagnostics for r in models):
            entry["diagnostics"] = {row.label: diagnostics_cell(rows[row]) for row in sorted(rows, key=Row.order)}
        name = f"{prior}, {iters} iterations" if several else prior
        name += "" if method == DEFAULT_METHOD else f", {method}"
        report[name] = {"prior": prior, "iters": iters, "method": method, **entry}
    return report


def recommendation(rep: Dict, row: str, pairs: int) -> Dict:
    """The length plan's rule for `configs/recommended.yaml`: at the longest length whose Splatfacto rows all have
    `pairs` (fold, seed) units (a length still running does not count), does `row` gain over RGB-only with a 95 %
    interval above 0 on the fold views? `iters` None: no length is complete."""
    done = [e for e in rep.values() if e["method"] == DEFAULT_METHOD and e["rows"]]
    done = [e for e in done if all(len(c["seeds"]) == pairs for c in e["rows"].values())]
    if not done:
        return {"iters": None, "contrast": None, "passes": False}
    entry = max(done, key=lambda e: e["iters"])
    p = entry["contrasts"].get(f"{row} - RGB-only (psnr)")
    return {"iters": entry["iters"], "contrast": p, "passes": bool(p and p["lo"] is not None and p["lo"] > 0)}


def _index(names: List[str], name: str) -> int:
    return names.index(name) if name in names else len(names)


def report_entry(rows: Dict[Row, Dict], twins: list, views: str = "test") -> Dict:
    """The rows and contrasts of one test set: "test" (the fold views) or "between" (the skipped frames)."""
    order = sorted(rows, key=Row.order)
    entry: Dict = {"rows": {row.label: row_cell(rows[row], row, views) for row in order}, "contrasts": {}}
    entry["pairs"] = arm_contrasts(order)
    for a, b in entry["pairs"]:
        for m in CONTRAST_METRICS:
            pa = {u: r.metrics_of(views)[m] for u, r in rows[a].items() if r.metrics_of(views).get(m) is not None}
            pb = {u: r.metrics_of(views)[m] for u, r in rows[b].items() if r.metrics_of(views).get(m) is not None}
            p = paired(pa, pb)
            if p["n"]:
                entry["contrasts"][f"{a.label} - {b.label} ({m})"] = p
    entry["goal"] = {
        row.label: goal_verdict(entry, row.label, Row(row.arm, "global").label)
        for row in order
        if row.kind in ("tau", "auto")
    }
    # which code trained the rows (timing.json's code_identity; None: trained before it was recorded)
    codes = [(r.result.code or {}).get("source") for recs in rows.values() for r in recs.values()]
    entry["code"] = {str(c): codes.count(c) for c in sorted(set(codes), key=str)}
    # where the same job (same settings, same seed) ran under two code digests: do their metrics agree exactly?
    same = sum(all(a.metrics.get(m) == b.metrics.get(m) for m in ("psnr", "ssim")) for a, b in twins)
    entry["code_twins"] = {"jobs": len(twins), "bit_identical": same}
    if views == "between":
        entry["frames"] = sorted({(r.between or {}).get("frames") for recs in rows.values() for r in recs.values()},
                                 key=str)  # fmt: skip
    return entry


def row_cell(recs: Dict, row: Row, views: str = "test") -> Dict:
    cell: Dict = {"seeds": sorted(u for u in recs if recs[u].metrics_of(views))}
    for m in ("psnr", "ssim", "depth_abs_rel"):
        v = np.array([recs[u].metrics_of(views).get(m, np.nan) for u in cell["seeds"]], float)
        mean = float(np.mean(v)) if v.size else float("nan")
        cell[m] = {"mean": mean, "std": float(np.std(v, ddof=1)) if v.size > 1 else float("nan")}
    cell["chosen_tau"] = [recs[u].result.tau for u in cell["seeds"]] if row.kind == "auto" else None
    cell["prior"] = next(iter(recs.values())).prior
    return cell


DIAGNOSTICS = {
    "gaussians": ("gaussians",),
    "train_psnr": ("train_views", "psnr"),
    "coverage": ("mask", "coverage"),
    "mae_in": ("mask", "mae_in"),
    "mae_out": ("mask", "mae_out"),
    "abs_rel_in": ("mask", "abs_rel_in"),
    "abs_rel_out": ("mask", "abs_rel_out"),
}
"""The plan's diagnostics per row: where each lies in a record's `diagnostics` (extras.diagnostics)."""


def diagnostics_cell(recs: Dict) -> Dict:
    """Mean of each diagnostic over a row's models that have it (None: none has it); `models` / `with`: how many
    models the row has and how many carry diagnostics."""
    found = [r.diagnostics for r in recs.values() if r.diagnostics]
    cell: Dict = {"models": len(recs), "with": len(found)}
    for name, path in DIAGNOSTICS.items():
        values = []
        for d in found:
            for step in path:
                d = d.get(step) if isinstance(d, dict) else None
            values += [d] if isinstance(d, (int, float)) else []
        cell[name] = float(np.mean(values)) if values else None
    return cell


def goal_verdict(entry: Dict, row: str, own_global: str) -> Dict:
    """Issue 23's goal for one masked row of a prior (against RGB-only and `own_global`, its loss's tau-1 run): met,
    or which of its three conditions fail."""
    c = entry["contrasts"]
    fails = []
    for other in ("RGB-only", own_global):
        p = c.get(f"{row} - {other} (psnr)")
        if p is None or p["lo"] is None:
            fails.append(f"no paired interval against {other}")
        elif p["mean"] < GOAL_DB or p["lo"] <= 0:
            fails.append(f"vs {other} {p['mean']:+.3f} dB (CI {p['lo']:+.3f} .. {p['hi']:+.3f})")
    d = c.get(f"{row} - {own_global} (depth_abs_rel)")  # paired: the same seeds as the PSNR contrast
    if d is None or d["mean"] > 0:
        fails.append(
            f"no paired AbsRel against {own_global}" if d is None else f"AbsRel {d['mean']:+.3f} over {own_global}'s"
        )
    return {"met": not fails, "fails": fails, "own_global": own_global}


def _heading(name: str, entry: Dict) -> str:
    net = next(iter(entry["rows"].values()), {}).get("prior") or {}
    code = ", ".join(f"{c} ({n} models)" for c, n in entry["code"].items())
    mixed = " - MIXED: the contrasts compare models of different code" if len(entry["code"]) > 1 else ""
    twins = entry["code_twins"]
    if mixed and twins["jobs"]:
        mixed += (
            f"; {twins['jobs']} job(s) trained under two of them give bit-identical PSNR and SSIM in "
            f"{twins['bit_identical']}"
        )
    return (
        f"## {name}: {net.get('prior_model')} ({str(net.get('prior_checkpoint_id'))[:12]}), "
        f"{net.get('space')}/{net.get('fit')} fit, bound_shift {net.get('bound_shift')}, "
        f"beyond_reach {net.get('beyond_reach')}\n\ncode (source digest of reliable_depth): {code}{mixed}\n"
    )


def entry_text(name: str, entry: Dict) -> str:
    """One prior's (and length's) rows, contrasts and goal verdicts, as `show` prints them; then, where the records
    have them, the same on the between frames (the goal is judged on the fold views alone) and the diagnostics."""
    lines = [_heading(name, entry), *_tables(entry)]
    for row, g in entry["goal"].items():
        verdict = "met" if g["met"] else "not met: " + "; ".join(g["fails"])
        lines.append(
            f"\ngoal (>= {GOAL_DB} dB over RGB-only and {g['own_global']}, CIs above 0, AbsRel no worse), "
            f"{row}: {verdict}"
        )
    if "between" in entry:
        frames = ", ".join(str(f) for f in entry["between"]["frames"])
        lines += [f"\n### {name}: the between frames ({frames} frames the subsample skips; the second test set)\n"]
        lines += _tables(entry["between"])
    if "diagnostics" in entry:
        lines += ["", *diagnostics_lines(name, entry["diagnostics"])]
    return "\n".join(lines) + "\n"


def _tables(entry: Dict) -> List[str]:
    folds = any(isinstance(u, (tuple, list)) for c in entry["rows"].values() for u in c["seeds"])
    unit, same, per_unit = (
        ("(fold, seed)", "same fold and seed", "per pair") if folds else ("seeds", "same seed", "per seed")
    )
    lines = [f"| row | {unit} | PSNR | SSIM | AbsRel |\n|---|---|---|---|---|"]
    for row, c in entry["rows"].items():
        cols = " | ".join(f"{c[m]['mean']:.3f} ± {c[m]['std']:.3f}" for m in ("psnr", "ssim", "depth_abs_rel"))
        lines.append(f"| {row} | {len(c['seeds'])} | {cols} |")
    lines.append(f"\n| paired difference ({same}) | n | mean | 95 % CI | {per_unit} |\n|---|---|---|---|---|")
    for name_, p in entry["contrasts"].items():
        ci = f"{p['lo']:+.3f} .. {p['hi']:+.3f}" if p["lo"] is not None else "n/a"
        per = ", ".join(f"{d:+.2f}" for d in p["per_seed"])
        lines.append(f"| {name_} | {p['n']} | {p['mean']:+.3f} | {ci} | {per} |")
    return lines


def diagnostics_lines(name: str, cells: Dict[str, Dict]) -> List[str]:
    """The plan's diagnostics per row (means over its models); what no model has is named as missing."""

    def fmt(v, digits=3):
        return "n/a" if v is None else f"{v:.{digits}f}"

    lines = [
        f"### {name}: diagnostics (means over the row's models; mask and prior error on the training views)\n",
        "| row | models | Gaussians | train-view PSNR | mask coverage | prior MAE in / out (m) | AbsRel in / out |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, c in cells.items():
        lines.append(
            f"| {row} | {c['with']}/{c['models']} | {fmt(c['gaussians'], 0)} | {fmt(c['train_psnr'])} | "
            f"{fmt(c['coverage'])} | {fmt(c['mae_in'])} / {fmt(c['mae_out'])} | "
            f"{fmt(c['abs_rel_in'])} / {fmt(c['abs_rel_out'])} |"
        )
    short = [row for row, c in cells.items() if c["with"] < c["models"]]
    lines.append(
        "\nmissing: " + (f"diagnostics of some models in {', '.join(short)}; " if short else "")
        + "the 1e-6 m camera nudge (3 seeds of RGB-only; amendment 1: at 3000 iterations on the CPU, 10,000 on the "
        "GPU) is not part of these records"
    )  # fmt: skip
    return lines


def validation_text(study: Dict, results: Path, prior: str) -> str:
    """The selection's own numbers: val-forms' and val-align's mean validation PSNR / AbsRel per (alignment option,
    form, tau), per seed ("" where neither ran)."""
    jobs = {**stage_records("val-forms", [results]), **stage_records("val-align", [results])}
    rgb = {r.unit: r.metrics["psnr"] for r in jobs.values() if r.result.variant is None}
    lines = []
    for option in own_fit_first(study, prior):
        rows = cells(jobs, prior, option, "validation")
        for (variant, tau), cell in sorted(rows.items(), key=lambda kv: -cell_mean(kv[1], 0)):  # best first
            units = sorted(cell)
            per = ", ".join(f"{cell[u][0]:.2f}" for u in units)
            lines.append(
                f"| {option or 'own fit'} | {variant} | {tau} | {len(units)} | {cell_mean(cell, 0):.3f} | "
                f"{cell_mean(cell, 1):.3f} | {per} |"
            )
    if not lines:
        return ""
    base = f"{np.mean(list(rgb.values())):.3f} dB over seeds {sorted(rgb)}" if rgb else "n/a"
    return (
        f"val-forms and val-align (validation views; RGB-only {base}):\n\n"
        "| option | form | tau | seeds | PSNR | AbsRel | PSNR per seed |\n|---|---|---|---|---|---|---|\n"
        + "\n".join(lines)
        + "\n\n"
    )


def show_answer(study: Dict, results: Path, screen_from: Path, seeds: Optional[Sequence[int]] = None) -> str:
    parts = []
    for name, entry in answer_report(study, results, seeds).items():
        parts.append(entry_text(name, entry) + "\n" + validation_text(study, results, entry["prior"]))
    sel = answer_selection(study, [results], depth_selection([screen_from]), str(screen_from))
    return "".join(parts) + json.dumps(to_plain(sel), indent=1) + "\n"


def show_depth(study: Dict, results: Path) -> str:
    """Every stage's runs (RGB-only first, then by form, tau and lambda), then the selection."""
    from reliable_depth.report import markdown_table

    parts = []
    for stage in study["stages"]:
        jobs = stage_records(stage, results)
        if not jobs:
            continue
        rows = [depth_row(r) for r in jobs.values()]
        rows.sort(key=lambda r: (r["init"], r["variant"] != "RGB-only", r["variant"], str(r["tau"]), r["lambda"]))
        table = markdown_table(rows, list(rows[0]), digits={"tau": 2, "lambda": 3, "s/it": 4})
        parts.append(f"## {stage}\n\n{table}\n")
    return "".join(parts) + json.dumps(to_plain(depth_selection(results, study)), indent=1) + "\n"


def depth_row(r: Record) -> Dict:
    res = r.result
    return {
        "init": res.init,
        "variant": res.variant or "RGB-only",
        "tau": ("auto: " if res.tau_setting == "auto" else "") + (f"{res.tau:.2f}" if res.tau is not None else "n/a"),
        "lambda": res.lam,
        "psnr": res.metrics.get("psnr"),
        "ssim": res.metrics.get("ssim"),
        "abs_rel": res.metrics.get("depth_abs_rel"),
        "rmse": res.metrics.get("depth_rmse"),
        "s/it": res.seconds_per_iteration,
    }
