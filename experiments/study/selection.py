"""The two selection rules, applied to validation views only (never the test views).

- `depth_selection`: the frozen depth study's screen (configs/study_depth.yaml): a lambda per loss form, the recipe
  (form, lambda, tau), an option of the `options` stage that joins it, tau auto from `validate`.
- `answer_selection`: the answer study's rules (configs/study/answer.yaml): the recipe's form per prior from
  `val-forms`, its alignment option and tau from `val-align`, the recipe's prior; `how` says how each was made.
A study whose arms are all fixed in its YAML (no `recipe`/`all` variants) needs neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from experiments.study import spec as specs
from experiments.study.records import Folders, Record, records_of, stage_records

Cells = Dict[Tuple[str, object], Dict[object, Tuple[float, Optional[float]]]]


def _psnr(r: Record) -> float:
    return r.metrics["psnr"]


def _abs_rel(r: Record) -> float:
    return r.metrics.get("depth_abs_rel") or 1e9


def depth_selection(results: Folders, study: Optional[Dict] = None) -> Dict:
    """The depth study's rules on its screen, options and validate stages."""
    study = study or specs.load_depth()
    screen = stage_records("screen", results)
    forms = {v["name"]: v for v in study["stages"]["screen"]["variants"]}
    best: Dict[str, Record] = {}
    for r in screen.values():
        v = r.result.variant
        if v is not None and (v not in best or _psnr(r) > _psnr(best[v])):
            best[v] = r
    out: Dict = {"lambda": {k: r.result.lam for k, r in best.items()}, "complete": set(best) == set(forms)}
    # the AbsRel bar: the best global (tau 1) MSE run of the screen
    mse_global = [r for r in screen.values() if r.result.variant == "mse" and r.result.tau == 1.0]
    mse = max(mse_global, key=_psnr) if mse_global else None
    bar = mse.metrics.get("depth_abs_rel", 1e9) if mse else 1e9
    eligible = [r for r in best.values() if _abs_rel(r) <= bar]
    if eligible:
        rec = max(eligible, key=_psnr)
        out["recipe"] = {"variant": rec.result.variant, "lambda": rec.result.lam, "tau": rec.result.tau}
        _join_option(study, results, screen, forms, out["recipe"], bar)
        name = recipe_variant(out["recipe"], forms)["name"]
        val = [r for r in stage_records("validate", results).values() if r.result.variant == name]
        # an auto run stands for the procedure (tau chosen per baseline), not for the value it chose here
        candidates = [(_psnr(rec), rec.result.tau)] + [(_psnr(r), r.tau_setting()) for r in val]
        out["recipe"]["tau"] = max(candidates, key=lambda c: c[0])[1]
        out["recipe"]["tau_candidates"] = [{"psnr": p, "tau": t} for p, t in candidates]
    return out


def _join_option(study: Dict, results: Folders, screen: Dict, forms: Dict, recipe: Dict, bar: float) -> None:
    """An option of the `options` stage (tau 1) joins the recipe if it beats the recipe's own global screen run."""
    own = [
        r
        for r in screen.values()
        if r.result.variant == recipe["variant"] and r.result.lam == recipe["lambda"] and r.result.tau == 1.0
    ]
    options = {v["name"]: v for v in study["stages"].get("options", {}).get("variants", []) if isinstance(v, dict)}
    tried = [r for r in stage_records("options", results).values() if r.result.variant in options]
    better = [r for r in tried if own and _psnr(r) > _psnr(own[0]) and _abs_rel(r) <= bar]
    if better:
        win = max(better, key=_psnr).result.variant
        recipe["option"] = win
        recipe["model"] = recipe_option(options[win], forms, recipe, "selection")["model"]


def recipe_option(v: Dict, forms: Dict, recipe: Optional[Dict], stage: str) -> Dict:
    """A variant of the recipe: its loss form and lambda with `model` options added. `final_ratio` sets an exponential
    schedule's last weight as a fraction of the recipe's lambda (Inria 3DGS: 1.0 -> 0.01 is a ratio of 0.01)."""
    if recipe is None:
        raise SystemExit(f"stage {stage}: the recipe is not chosen yet (run the screen stage first)")
    unknown = set(v) - {"name", "of", "model", "final_ratio"}
    if unknown or "name" not in v:
        raise SystemExit(f"stage {stage}: a recipe option takes name, of, model, final_ratio (got {sorted(v)})")
    base = forms[recipe["variant"]]
    model = {**base.get("model", {}), **v.get("model", {})}
    if "final_ratio" in v:
        model["depth_lambda_final"] = recipe["lambda"] * float(v["final_ratio"])
    return {"name": v["name"], "model": model, "lambdas": [recipe["lambda"]]}


def recipe_variant(recipe: Dict, forms: Dict) -> Dict:
    """The recipe as a sweep variant: its form at its lambda, with the option that joined it (if any)."""
    if recipe.get("option"):
        name = f"{recipe['variant']}+{recipe['option']}"
        return {"name": name, "model": recipe["model"], "lambdas": [recipe["lambda"]]}
    return {**forms[recipe["variant"]], "lambdas": [recipe["lambda"]]}


# ---------------------------------------------------------------------------------------------------------------
# The answer study's rules


def option_applies(study: Dict, prior: str, option: Optional[str]) -> bool:
    """bound_shift bounds the shift of a disparity prior fitted in disparity space (pydnet-kitti's fit)."""
    if option is None:
        return True
    align = study["priors"][prior].get("align", {})
    return not study["align_options"][option].get("bound_shift") or align.get("space") == "disparity"


def stage_options(study: Dict, stage: str, prior: str) -> List[Optional[str]]:
    """The alignment options a stage with `options` trains for a prior (None: the prior's own fit)."""
    options = [None if o == "none" else o for o in study["stages"][stage]["options"]]
    return [o for o in options if option_applies(study, prior, o)]


def own_fit_first(study: Dict, prior: str) -> List[Optional[str]]:
    """The alignments the selection compares: the prior's own fit (None), then val-align's other options."""
    if "val-align" not in study["stages"]:
        return [None]
    return [None] + [o for o in stage_options(study, "val-align", prior) if o is not None]


def cells(records: Dict[str, Record], prior: str, option: Optional[str], views: str) -> Cells:
    """{(variant, tau setting): {unit: (psnr, abs_rel)}} of an arm's supervised jobs (unit: seed or (fold, seed))."""
    rows: Cells = {}
    for r in records.values():
        if r.is_arm(prior, option, views) and r.result.variant is not None:
            rows.setdefault((r.result.variant, r.tau_setting()), {})[r.unit] = (
                _psnr(r),
                r.metrics.get("depth_abs_rel"),
            )
    return rows


def cell_mean(cell: Dict, i: int) -> float:
    return float(np.mean([v[i] if v[i] is not None else np.nan for v in cell.values()]))


def _units(study: Dict, stage: str) -> int:
    return len(study["stages"][stage]["seeds"]) * len(specs.folds(study, stage))


def answer_selection(study: Dict, results: List[Path], base: Dict, source: str) -> Dict:
    """The rules of configs/study/answer.yaml applied to the validation stages (never the test views); `base` is the
    screen's selection (lambdas, a fallback recipe) from `source`. `how` says how each choice was made."""
    if not {"val-forms", "val-align"} <= set(study["stages"]):  # e.g. issue 31's study: every arm in its YAML
        how = "no val-forms and val-align stages: the arms are fixed in the config (their lambdas too), none is chosen"
        return {"lambda": {}, "recipe": {}, "align_option": {}, "tau": {}, "how": {"recipe": how}}
    sel: Dict = {"lambda": base.get("lambda", {}), "recipe": {}, "align_option": {}, "tau": {}, "how": {}}
    sel["how"]["lambda"] = f"screen ({source}): per form the lambda with the higher validation PSNR, seed 0"
    forms_jobs = stage_records("val-forms", results)
    both = records_of(["val-forms", "val-align"], results)
    for prior in study["priors"]:
        _choose_recipe(study, sel, prior, cells(forms_jobs, prior, None, "validation"), base, source)
        if prior in sel["recipe"]:
            _choose_alignment(study, sel, prior, both)
    waiting = [p for p in study["priors"] if p not in sel.get("score", {})]
    if sel.get("score") and not waiting:
        best = max(sel["score"], key=sel["score"].get)
        sel["prior"] = best
        sel["how"]["prior"] = f"val-align: the prior whose recipe scores the higher mean validation PSNR -> {best}"
    elif sel.get("score"):  # a prior not yet scored could still win: no choice until every prior has its score
        sel["how"]["prior"] = f"val-align not complete for {', '.join(waiting)}: no recipe prior yet"
    return sel


def _choose_recipe(study: Dict, sel: Dict, prior: str, rows: Cells, base: Dict, source: str) -> None:
    """val-forms: the (form, tau in {1, 0.18}) with the best mean PSNR at no worse mean AbsRel than global MSE."""
    forms = [v["name"] for v in study["forms"] if v["name"] in sel["lambda"]]
    seeds = study["stages"]["val-forms"]["seeds"]
    want = [(f, t) for f in forms for t in (1.0, 0.18)]
    if want and all(len(rows.get(c, {})) >= _units(study, "val-forms") for c in want):
        bar = cell_mean(rows[("mse", 1.0)], 1) if ("mse", 1.0) in rows else np.inf
        ok = [c for c in want if cell_mean(rows[c], 1) <= bar] or want
        form, tau = max(ok, key=lambda c: cell_mean(rows[c], 0))
        sel["recipe"][prior] = {"variant": form, "lambda": sel["lambda"][form], "tau": tau}
        sel["how"][f"recipe[{prior}]"] = (
            f"val-forms: best mean validation PSNR over seeds {seeds} among forms at no worse mean AbsRel than "
            f"global MSE ({form} at tau {tau:g}: {cell_mean(rows[(form, tau)], 0):.3f} dB)"
        )
    elif any(rows.values()):
        sel["how"][f"recipe[{prior}]"] = "val-forms incomplete: no recipe (finish the stage; its jobs are kept)"
    elif base.get("recipe"):
        r = base["recipe"]
        sel["recipe"][prior] = {"variant": r["variant"], "lambda": r["lambda"], "tau": r["tau"]}
        sel["how"][f"recipe[{prior}]"] = f"the screen's recipe ({source}: 1 seed, validation views; val-forms not run)"


def _choose_alignment(study: Dict, sel: Dict, prior: str, records: Dict[str, Record]) -> None:
    """val-align: an option joins the prior's alignment when its mean PSNR over seeds and taus beats the own fit's
    at no worse mean AbsRel; the recipe's tau is the own fit's best."""
    recipe = sel["recipe"][prior]
    options = own_fit_first(study, prior)  # the options val-align trains; the own fit is always the reference
    taus = study["stages"]["val-align"]["parts"][0]["taus"]
    arms = {o: cells(records, prior, o, "validation") for o in options}
    by_option = {o: [arms[o].get((recipe["variant"], t), {}) for t in taus] for o in options}
    if not all(len(c) >= _units(study, "val-align") for o in options for c in by_option[o]):
        sel["align_option"][prior] = None
        sel["how"][f"align_option[{prior}]"] = "val-align not complete: the prior's own fit (no option)"
        return
    score = {
        o: (np.mean([cell_mean(c, 0) for c in by_option[o]]), np.mean([cell_mean(c, 1) for c in by_option[o]]))
        for o in options
    }
    better = [o for o in options[1:] if score[o][0] > score[None][0] and score[o][1] <= score[None][1]]
    win = max(better, key=lambda o: score[o][0]) if better else None
    sel["align_option"][prior] = win
    sel["how"][f"align_option[{prior}]"] = (
        "val-align: "
        + ", ".join(f"{o or 'own fit'} {score[o][0]:.3f} dB / AbsRel {score[o][1]:.3f}" for o in options)
        + f" (mean over seeds and taus {taus}) -> {win or 'own fit'}"
    )
    base_cells = dict(zip(taus, by_option[None]))
    tau = max(taus, key=lambda t: cell_mean(base_cells[t], 0))
    sel["tau"][prior] = tau
    sel["how"][f"tau[{prior}]"] = f"val-align: best mean validation PSNR of taus {taus} -> {tau}"
    sel.setdefault("score", {})[prior] = cell_mean(base_cells[tau], 0)


def select(study: Dict, results: List[Path], screen_from: Path) -> Dict:
    """The selection of either kind: the depth study's from `results`; an answer-kind study's from `results`, its
    lambdas (and a fallback recipe) from the depth study's screen in `screen_from`."""
    if study["kind"] == "depth":
        return depth_selection(results, study)
    return answer_selection(study, results, depth_selection([screen_from]), str(screen_from))
