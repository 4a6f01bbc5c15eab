"""`run`: the one run loop of both studies. Each stage is a list of units (sweeps.stage_units); each unit's sweep
groups run whole through reliable_depth.sweep.run_local, and every finished job is written to OUT/study_<stage>.json
at once (records.Record), so a call cut short keeps what it finished and the same command goes on where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

from experiments.study import records
from experiments.study import spec as specs
from experiments.study.records import Record, run_result, stage_file
from experiments.study.scenes import FoldHook, Scenes, base_scene, fold_scene
from experiments.study.selection import answer_selection, depth_selection
from experiments.study.sweeps import VALIDATION_STAGES, Unit, stage_sweep, stage_units
from reliable_depth.decode import to_plain
from reliable_depth.io import code_identity, read_json, write_json


@dataclass
class Context:
    """What one call of `run` shares between its stages."""

    args: object
    study: Dict
    out: Path
    deadline: float
    machine: str = field(default_factory=records.machine)
    commit: Optional[str] = field(default_factory=records.commit)
    donors: Dict[tuple, Path] = field(default_factory=dict)
    """Finished RGB-only baselines of this call, by what the model depends on (donor_key)."""
    groups_left: Optional[int] = None
    threads: List[threading.Thread] = field(default_factory=list)

    @property
    def sources(self) -> List[Path]:
        """The results folders, newest first: this call's OUT, then the committed results."""
        return [self.out, Path(self.args.results)]

    def selection(self) -> Dict:
        screen = Path(self.args.selection_from or self.args.results)
        if self.study["kind"] == "depth":
            return depth_selection([self.out, screen], self.study)
        return answer_selection(self.study, self.sources, depth_selection([screen]), str(screen))

    def out_of_time(self) -> bool:
        return time.time() > self.deadline - self.args.job_s


class StageFile:
    """OUT/study_<stage>.json: the stage's finished jobs by key and the history of the calls that ran them."""

    def __init__(self, stage: str, ctx: Context, header: Dict):
        self.path = ctx.out / f"study_{stage}.json"
        earlier = stage_file(stage, ctx.sources)
        self.data = read_json(earlier) if earlier else {"stage": stage, **header, "jobs": {}, "calls": []}
        self.ctx, self.call, self.dirty = ctx, None, False

    def has(self, key: str) -> bool:
        return key in self.data["jobs"]

    def put(self, key: str, record: Record) -> None:
        self.data["jobs"][key] = record.to_json()
        self.dirty = True

    def open_call(self, sel: Dict) -> Dict:
        """This call's entry, made when it first trains something."""
        if self.call is None:
            self.call = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "card": self.ctx.machine}
            self.call.update(code=code_identity(), commit=self.ctx.commit, selection=to_plain(sel), stats=[])
            self.data["calls"].append(self.call)
            self.dirty = True
        return self.call

    def save(self) -> None:
        """Written when this call changed it (a job recorded, a call begun), so a call with nothing to do leaves
        OUT as it was."""
        if self.dirty:
            write_json(self.path, self.data)


def run(args, study: Dict, fold_hook: FoldHook = fold_scene) -> None:
    """Every stage of `args.stages`, unit by unit, until the stages are done or the budget is spent."""
    if getattr(args, "screen_taus", None):
        study["stages"]["screen"]["taus"] = args.screen_taus
    if args.jobs_per_gpu:
        study["jobs_per_gpu"] = args.jobs_per_gpu
    ctx = Context(args, study, Path(args.out), time.time() + args.budget_s, groups_left=args.max_groups)
    ctx.out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work)
    base, resolution = base_scene(args, study, work)
    val_name = f"scene_{resolution}_val" if study["kind"] == "depth" else None
    scenes = Scenes(base, work, fold_hook, val_name)
    if getattr(args, "prestart_baselines", False):
        ctx.threads = prestart_baselines(ctx, scenes.of("test"), work)
    for stage in args.stages:
        sel = ctx.selection()
        lengths = specs.lengths(study, stage, args.iters)
        header = {"card": ctx.machine, "iters": lengths[0] if len(lengths) == 1 else lengths, "resolution": resolution}
        book, others = StageFile(stage, ctx, header), None
        for unit in stage_units(study, stage, sel, scenes, work, args):
            if others is None and not unit.own_stage_only:
                others = records.all_records(ctx.sources)
            if not run_unit(ctx, unit, book, sel, others or {}):
                print("[stop] budget spent: rerun the same command to go on (finished jobs are kept)")
                return
    print(json.dumps(to_plain(ctx.selection()), indent=1))


def run_unit(ctx: Context, unit: Unit, book: StageFile, sel: Dict, others: Dict[str, Record]) -> bool:
    """The unit's unfinished (sweep group) jobs; False when the budget is spent."""
    from reliable_depth import sweep

    plans = []
    for cfg in unit.sweeps:
        sweep.prepare_scenes(cfg)
        plans.append(sweep.plan(cfg))
        for job in plans[-1][0] + plans[-1][1]:  # finished in another stage (same key): recorded here too
            key = unit.key(job.label())
            if key in others and not book.has(key):
                book.put(key, others[key])
            if book.has(key):  # finished in an earlier call: its extras if they are missing or of another checkpoint
                add_extras(ctx, book, key, Path(job.run or job.baseline), job.kind == "baseline")
    book.save()
    pending = pending_groups(ctx, unit, book, plans)
    for cfg, (baselines, supervised) in zip(unit.sweeps, plans):
        todo = [j for j in supervised if j.group() in pending and not book.has(unit.key(j.label()))]
        base_todo = [b for b in baselines if b.group() in pending]
        print(
            f"== {unit.stage} {unit.name}: {len(base_todo)} baseline(s), {len(todo)} supervised job(s) on {ctx.machine}"
        )
        if not todo and not base_todo:
            continue
        for b in base_todo:
            share_baseline(b, ctx.donors.get(donor_key(unit, b)))
        call = book.open_call(sel)
        book.save()
        alive = sum(t.is_alive() for t in ctx.threads)
        if alive and cfg.jobs_per_gpu != "auto":
            cfg.jobs_per_gpu = max(1, int(cfg.jobs_per_gpu) - alive)  # slots the prestarted baselines hold
        try:
            on_done = recorder(ctx, unit, book, call)
            stats = sweep.run_local(cfg, base_todo, todo, deadline=ctx.deadline - ctx.args.job_s, on_done=on_done)
        except sweep.JobFailures as err:
            print(err)
            stats = {"failures": str(err)}
        for label, seconds in stats.pop("job_seconds", {}).items():
            if book.has(unit.key(label)):
                book.data["jobs"][unit.key(label)]["job_wall_seconds"] = seconds
        call["stats"].append({"unit": unit.name, **stats})
        book.save()
        if unit.table and (Path(cfg.output) / "results.md").exists():
            shutil.copy(Path(cfg.output) / "results.md", ctx.out / unit.table)
        if ctx.out_of_time():
            return False
    book.save()
    return True


def pending_groups(ctx: Context, unit: Unit, book: StageFile, plans) -> List[str]:
    """The sweep groups with an unfinished job, each to run whole in this call (its RGB-only model does not outlive
    the call's machine): supervised jobs' groups first; at most --max-groups over the call."""
    pending = sorted({j.group() for _, sup in plans for j in sup if not book.has(unit.key(j.label()))})
    bases = {b.group() for base, _ in plans for b in base if not book.has(unit.key(b.label()))}
    pending += sorted(bases - set(pending))
    if ctx.groups_left is not None:
        pending = pending[: max(ctx.groups_left, 0)]
        ctx.groups_left -= len(pending)
    return pending


def recorder(ctx: Context, unit: Unit, book: StageFile, call: Dict):
    """run_local's on_done: each finished job's record into the stage file at once."""

    def on_done(job, ok):
        folder = Path(job.run or job.baseline)
        key = unit.key(job.label())
        if ok and (folder / "result.json").exists():
            result = run_result(read_json(folder / "result.json"), str(folder))
            arm = unit.arm.record() if unit.arm else None
            prior = records.prior_provenance(Path(job.baseline))
            book.put(key, Record(result, ctx.machine, arm, prior, unit.fold, ctx.commit))
            add_extras(ctx, book, key, folder, job.kind == "baseline")
            if job.kind == "baseline":
                ctx.donors.setdefault(donor_key(unit, job), Path(job.baseline))
        else:
            call.setdefault("failed", []).append(key)
        book.save()

    return on_done


def add_extras(ctx: Context, book: StageFile, key: str, folder: Path, baseline: bool) -> None:
    """The study's extras of a finished job's model (extras.py: `between` and `diagnostics`, where the study asks for
    them) into its record, unless it has them for the model's current checkpoint. A failure is said and left for the
    next call: the training's record stays as it is."""
    from experiments.study import extras

    wanted = [name for name in ("between", "diagnostics") if ctx.study.get(name)]
    job = book.data["jobs"][key]
    if not wanted or not (folder / "result.json").exists():
        return
    try:
        checkpoint = extras.checkpoint_of(folder)  # once per job: each is a full checkpoint check
        if all(name in job for name in wanted) and not extras.stale(job, folder, checkpoint):
            return
        if "between" in wanted:
            job["between"] = extras.between_metrics(folder, checkpoint=checkpoint)
        if "diagnostics" in wanted:
            job["diagnostics"] = extras.diagnostics(folder, baseline, checkpoint)
    except Exception as err:  # noqa: BLE001 - an extra must not cost the call its other jobs
        print(f"[extra] {key}: {type(err).__name__}: {err} (tried again by the next call)")
    book.dirty = True


def donor_key(unit: Unit, job) -> tuple:
    """What an RGB-only model depends on here: views, length, the scene (fold), method, init and seed."""
    return (unit.views, unit.iters, str(Path(job.scene_path).resolve()), job.method, job.init, job.seed)


def share_baseline(job, donor: Optional[Path]) -> None:
    """RGB-only never reads the prior (its training key leaves the depth target out): a finished baseline of the same
    views, length, scene and seed in another arm's folder (this call) is copied in, so its training is skipped and
    only its prior, alignment and masks are redone. Every prior's rows then pair with the same RGB-only model."""
    target = Path(job.baseline)
    if donor is None or donor == target or (target / "result.json").exists():
        return
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(donor, target, symlinks=True)


def prestart_baselines(ctx: Context, scene: Path, work: Path) -> List[threading.Thread]:
    """The depth study: the RGB-only baselines of the later stages now, one slot each, beside the first stage's jobs:
    they need no selection, and a supervised job of theirs can then start as soon as the selection exists."""
    from reliable_depth.sweep import plan, run_local

    study, args = ctx.study, ctx.args
    placeholder = {"lambda": {}, "recipe": None}
    threads, seen = [], set()
    for stage in [s for s in args.stages[1:] if s not in VALIDATION_STAGES]:
        # the baseline depends on neither variant nor tau: any placeholder plans it
        spec = {**study["stages"][stage], "variants": [study["stages"]["screen"]["variants"][0]], "taus": [1.0]}
        one = {**study, "stages": {**study["stages"], stage: spec}}
        cfg = dataclasses.replace(
            stage_sweep(one, stage, scene, work / "test", placeholder, args.iters), jobs_per_gpu=1
        )
        baselines = [b for b in plan(cfg)[0] if b.label() not in seen]
        seen.update(b.label() for b in baselines)
        for b in baselines:
            t = threading.Thread(target=run_local, args=(cfg, [b], []), kwargs={"log": print}, daemon=True)
            t.start()
            threads.append(t)
            print(f"[pre ] {b.label()} started beside the first stage")
    return threads
