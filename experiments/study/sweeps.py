"""The sweeps of a stage (reliable_depth.sweep), as the run loop's units: what trains together in one folder.

The depth study: one sweep per stage (validation stages on the validation copy of the scene). An answer-kind study:
per arm - (prior, alignment option, length, fold) - one sweep per part of the stage, in one folder, so the parts
share their RGB-only baselines; a part's variants are literal ({name, model, lambdas}: arms fixed in the YAML) or
named by the selection (`all`, `paper`, `recipe`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional

from experiments.study import spec as specs
from experiments.study.scenes import Scenes
from experiments.study.selection import option_applies, recipe_option, recipe_variant, stage_options
from reliable_depth.decode import decode

VALIDATION_STAGES = ("screen", "validate", "options", "align-depth", "screen-seeds")
"""The depth study's stages on validation views."""


@dataclass
class Arm:
    """One sweep group of an answer-kind stage: a prior with an alignment option (None: the prior's own fit) on one
    view split, at one length, on one fold (None: the scene's own split), with one backbone (the stage's `method`)."""

    stage: str
    prior: str
    option: Optional[str]
    views: str
    iters: int
    fold: Optional[int] = None
    method: str = specs.DEFAULT_METHOD

    def name(self) -> str:
        return self.prior + (f"+{self.option}" if self.option else "")

    def folder(self) -> str:
        fold = "" if self.fold is None else f"-fold{self.fold}"
        # another backbone's folder (and keys) apart from Splatfacto's at the same length and fold: its own baselines
        method = "" if self.method == specs.DEFAULT_METHOD else f"-{self.method.removesuffix('-masked')}"
        return f"{'val' if self.views == 'validation' else 'test'}-{self.iters}{fold}{method}-{self.name()}"

    def key(self, label: str) -> str:
        """A job's key in the study records: the same key in two stages is the same training."""
        return f"{self.folder()}/{label}"

    def record(self) -> Dict:
        out = {"stage": self.stage, "prior": self.prior, "option": self.option, "views": self.views}
        return out if self.method == specs.DEFAULT_METHOD else {**out, "method": self.method}


@dataclass
class Unit:
    """What the run loop trains as one: sweeps in one folder (their RGB-only baselines shared)."""

    stage: str
    name: str
    sweeps: list
    views: str
    iters: int
    arm: Optional[Arm] = None
    own_stage_only: bool = False
    """The depth study's labels repeat between its stages' folders: only the stage's own records stand for its jobs."""
    table: Optional[str] = None
    """Copy the folder's results.md to OUT/<table> after each sweep."""

    def key(self, label: str) -> str:
        return self.arm.key(label) if self.arm else label

    @property
    def fold(self) -> Optional[int]:
        return self.arm.fold if self.arm else None


def _sweep(study: Dict, name: str, output: Path, scene: Path, variants: List, train: Dict, where: str, **grid):
    from reliable_depth.sweep import SweepConfig

    data = {
        "name": name,
        "output": str(output),
        "scenes": [{"name": Path(scene).name, "data": str(scene)}],
        "variants": variants,
        "lambdas": [1.0],  # unused: every variant has its own lambdas
        "train": specs.merge_train(study.get("train", {}), train),
        "executor": study.get("executor", "local-gpus"),
        "jobs_per_gpu": study.get("jobs_per_gpu", "auto"),
        **grid,
    }
    return decode(SweepConfig, data, where)


# ---------------------------------------------------------------------------------------------------------------
# The depth study


def stage_sweep(study, stage, scene, output, sel, iters=None, train_extra=None, max_variants=None):
    """The depth study's sweep of a stage: its variants resolved against the screen's selection `sel`."""
    spec = dict(study["stages"][stage])
    stage_iters = spec.pop("iters", None)
    forms = {v["name"]: v for v in study["stages"]["screen"]["variants"]}
    recipe = sel.get("recipe")
    spec_variants = list(spec.pop("variants"))
    # named variants ("all", "recipe", a form) and recipe options take the screen's choices; a literal dict does not
    needs_selection = stage != "screen" and any(isinstance(v, str) or "of" in v for v in spec_variants)
    if needs_selection and not sel.get("complete") and not max_variants:
        # a recipe chosen from part of the screen (a call that ended early) would not be the stated rule's choice
        raise SystemExit(f"stage {stage}: the screen is not complete (finish it first; its finished jobs are kept)")
    variants = []
    for v in spec_variants:
        if v == "all":
            variants += [{**forms[n], "lambdas": [sel["lambda"][n]]} for n in forms if n in sel["lambda"]]
        elif isinstance(v, str) and v in forms:
            if v in sel["lambda"] and not (recipe and recipe["variant"] == v and "recipe" in spec_variants):
                variants.append({**forms[v], "lambdas": [sel["lambda"][v]]})
        elif v == "recipe":
            if recipe is None:
                raise SystemExit(f"stage {stage}: the recipe is not chosen yet (run the screen stage first)")
            variants.append(recipe_variant(recipe, forms))
        elif isinstance(v, dict) and v.get("of") == "recipe":
            variants.append(recipe_option(v, forms, recipe, stage))
        else:
            variants.append(v)
    variants = variants[:max_variants] if max_variants else variants
    if spec.get("taus") == ["recipe"]:
        spec["taus"] = sorted({1.0, recipe["tau"]}, key=lambda t: (t == "auto", t))
    train = {"iters": iters or stage_iters or study["iters"], **(train_extra or {})}
    name = f"{study['name']}_{stage}"
    return _sweep(study, name, output, scene, variants, train, f"{specs.STUDY}.stages.{stage}", **spec)


def depth_units(study: Dict, stage: str, sel: Dict, scenes: Scenes, work: Path, args) -> Iterator[Unit]:
    views = "validation" if stage in VALIDATION_STAGES else "test"
    extra = {"random_points": 2000, "device": "cpu"} if args.smoke else None
    if args.random_points:
        extra = {**(extra or {}), "random_points": args.random_points}
    # stages on one scene share one sweep folder, so their common RGB-only baseline is trained once per call
    folder = work / ("val" if views == "validation" else "test")
    if {"prior", "align"} & set(study["stages"][stage]):
        folder = folder.with_name(f"{folder.name}-{stage}")  # another prior: its runs would replace the others'
    cfg = stage_sweep(study, stage, scenes.of(views), folder, sel, args.iters, extra, 2 if args.smoke else None)
    yield Unit(stage, views, [cfg], views, cfg.train.iters, own_stage_only=True, table=f"results_{stage}.md")


# ---------------------------------------------------------------------------------------------------------------
# Answer-kind studies


def stage_arms(study: Dict, stage: str, sel: Dict, iters: Optional[int] = None) -> List[Arm]:
    """The arms of a stage: every length and fold; every prior; with the stage's `options` each applicable one, else
    the selected one."""
    spec = study["stages"][stage]
    method = specs.stage_method(study, stage)
    arms = []
    for n in specs.lengths(study, stage, iters):
        for fold in specs.folds(study, stage):
            for prior in study["priors"]:
                if "options" in spec:
                    options = stage_options(study, stage, prior)
                else:
                    options = [sel.get("align_option", {}).get(prior)]
                arms += [
                    Arm(stage, prior, o, spec["views"], n, fold, method)
                    for o in options
                    if option_applies(study, prior, o)
                ]
    return arms


def part_variants(study: Dict, arm: Arm, part: Dict, sel: Dict) -> List[Dict]:
    """A part's variants: literal ones as written, `all` (every form at its selected lambda), `paper`, `recipe`."""
    forms = {v["name"]: v for v in study["all_forms"]}
    recipe = sel.get("recipe", {}).get(arm.prior)
    variants = []
    for v in part["variants"]:
        if isinstance(v, dict):
            variants.append(v)
        elif v == "all":
            names = [f["name"] for f in study["forms"]]
            variants += [{**forms[n], "lambdas": [sel["lambda"][n]]} for n in names if n in sel["lambda"]]
        elif v == "paper":
            variants.append(study["paper"])
        elif v == "recipe":
            if recipe is None:
                raise SystemExit(
                    f"stage {arm.stage}: no recipe for {arm.prior} yet (run val-forms, or pass "
                    "--selection-from a screening that chose one)"
                )
            variants.append({**forms[recipe["variant"]], "lambdas": [recipe["lambda"]]})
    if not variants:
        raise SystemExit(
            f"stage {arm.stage}: no loss form has a selected lambda (run the screen of {specs.STUDY}, or "
            "pass --selection-from docs/results/study_cpu)"
        )
    return variants


def arm_sweeps(study: Dict, arm: Arm, scene: Path, work: Path, sel: Dict, train_extra=None):
    """The sweeps of an arm (one per part of its stage, in one folder: they share the RGB-only baseline)."""
    spec = study["stages"][arm.stage]
    prior = study["priors"][arm.prior]
    align = {**prior.get("align", {}), **(study["align_options"][arm.option] if arm.option else {})}
    train = specs.merge_train(specs.stage_train(study, arm.stage), {"iters": arm.iters, **(train_extra or {})})
    out = []
    for i, part in enumerate(spec["parts"]):
        variants = part_variants(study, arm, part, sel)
        extra = {}
        if "ablation" in part:
            recipe = sel["recipe"][arm.prior]
            extra["ablation"] = {"tau": 0.18, "lam": recipe["lambda"], "variant": recipe["variant"], **part["ablation"]}
        out.append(
            _sweep(
                study,
                f"{study['name']}_{arm.stage}_{arm.name()}_{i}",
                work / arm.folder(),
                scene,
                variants,
                train,
                f"{specs.STUDY}.stages.{arm.stage}.parts[{i}]",
                methods=[arm.method],
                inits=study.get("inits", ["random"]),
                taus=part["taus"],
                seeds=spec["seeds"],
                prior=prior_on_this_machine(prior["prior"], scene),
                align=align,
                **extra,
            )
        )
    return out


def answer_units(study: Dict, stage: str, sel: Dict, scenes: Scenes, work: Path, args) -> Iterator[Unit]:
    extra = {"device": args.device} if args.device else {}
    if args.random_points or args.smoke:
        extra["random_points"] = args.random_points or 2000
    for arm in stage_arms(study, stage, sel, args.iters):
        cfgs = arm_sweeps(study, arm, scenes.of(arm.views, arm.fold), work, sel, extra)
        yield Unit(stage, arm.name(), cfgs, arm.views, arm.iters, arm=arm)


def stage_units(study: Dict, stage: str, sel: Dict, scenes: Scenes, work: Path, args) -> Iterator[Unit]:
    """The units of a stage, made one at a time (a unit's sweeps need the selection the earlier ones fed)."""
    units = depth_units if study["kind"] == "depth" else answer_units
    return units(study, stage, sel, scenes, work, args)


def prior_on_this_machine(prior: Dict, scene: Path) -> Dict:
    """The prior's config, or its maps that benchmarks/scenes.py packed (SCENE/priors/NAME, read as
    precomputed) where its weights are not on this machine (the GPU machine: research-only weights never travel)."""
    ckpt = prior.get("checkpoint")
    name = prior.get("name") or prior.get("backend", "pydnet")
    if ckpt and not Path(ckpt).exists() and (Path(scene) / "priors" / name / "prior.json").exists():
        return {"backend": "precomputed", "name": name}
    return prior


def plan_lines(study: Dict, stages: Optional[List[str]], iters: Optional[int], slots: int) -> List[str]:
    """Trainings per stage of an answer-kind study (before any shared baseline) and the rounds of `slots` at once."""
    from reliable_depth.sweep import plan

    sel = {
        "lambda": {v["name"]: 0.1 for v in study["forms"]},
        "align_option": {},
        "recipe": {p: {"variant": study["forms"][0]["name"], "lambda": 0.1, "tau": 0.18} for p in study["priors"]},
    }
    lines, total = [], 0
    for stage in stages or list(study["stages"]):
        n_base = n_sup = 0
        for arm in stage_arms(study, stage, sel, iters):
            seen = set()
            for cfg in arm_sweeps(study, arm, Path("scene"), Path("/tmp/plan"), sel):
                b, s = plan(cfg)
                n_base += len({x.group() for x in b} - seen)
                seen |= {x.group() for x in b}
                n_sup += len(s)
        # one RGB-only model per (length, fold, seed) once baselines are shared across arms
        shared = (
            len(study["stages"][stage]["seeds"])
            * len(specs.folds(study, stage))
            * len(specs.lengths(study, stage, iters))
        )
        lengths = ", ".join(str(n) for n in specs.lengths(study, stage))
        rounds = -(-shared // slots) + -(-n_sup // slots)
        lines.append(
            f"{stage}: {n_sup} supervised + {shared}-{n_base} RGB-only trainings ({lengths} iterations), about "
            f"{rounds} rounds of {slots} at once"
        )
        total += n_sup + shared
    return lines + [f"total: about {total} trainings"]
