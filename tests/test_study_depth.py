"""The frozen depth study (configs/study_depth.yaml, experiments/study/): its selection rule, a sweep per stage, and
`show` over the committed records (docs/results/study_cpu) through the study's one record loader."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from experiments.study import cli, records, selection, spec, sweeps
from reliable_depth.io import write_json
from reliable_depth.protocol.run import RunResult
from reliable_depth.sweep import plan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "study_depth.yaml"
COMMITTED = ROOT / "docs" / "results" / "study_cpu"


def rec(variant, lam, tau, psnr, absrel):
    """A screen record as the run loop writes it (the protocol's RunResult of the model, plus the machine)."""
    result = RunResult("s", "scene", "splatfacto-masked", 0, "random", tau, lam, "low", None, 3000, {})
    result.variant, result.metrics = variant, {"psnr": psnr, "depth_abs_rel": absrel}
    return records.Record(result, machine="cpu").to_json()


def test_study_selection_adopts_an_option_only_when_it_beats_the_recipe(tmp_path):
    """The stated rule on made-up validation records: an option joins the recipe when its validation PSNR beats the
    recipe's own global screen run at no worse AbsRel than the MSE bar; later stages then train the combined variant."""
    study = spec.load_depth(CONFIG)
    screen = {
        "a": rec("mse", 0.01, 1.0, 16.0, 0.40),
        "b": rec("inverse-l1", 0.1, 1.0, 16.4, 0.39),
        "c": rec("pearson", 0.05, 1.0, 16.6, 0.45),  # better PSNR, worse AbsRel than the MSE bar: not eligible
    }
    write_json(tmp_path / "study_screen.json", {"jobs": screen})
    sel = selection.depth_selection(tmp_path, study)
    assert sel["recipe"]["variant"] == "inverse-l1" and "option" not in sel["recipe"]

    options = {"x": rec("exp", 0.1, 1.0, 16.5, 0.38), "y": rec("trim5", 0.1, 1.0, 16.9, 0.41)}  # trim5: AbsRel > bar
    write_json(tmp_path / "study_options.json", {"jobs": options})
    sel = selection.depth_selection(tmp_path, study)
    assert sel["recipe"]["option"] == "exp"
    assert sel["recipe"]["model"]["depth_lambda_schedule"] == "exponential"
    assert sel["recipe"]["model"]["depth_lambda_final"] == 0.1 * 0.01
    with pytest.raises(SystemExit, match="screen is not complete"):  # 3 of the 6 forms screened
        sweeps.stage_sweep(study, "seeds", tmp_path, tmp_path / "s", sel)
    sel["complete"] = True
    seeds = sweeps.stage_sweep(study, "seeds", tmp_path, tmp_path / "s", sel).variants
    assert [v.name for v in seeds] == ["inverse-l1+exp"] and seeds[0].model["depth_loss"] == "inverse-l1"

    write_json(tmp_path / "study_options.json", {"jobs": {"x": rec("exp", 0.1, 1.0, 16.3, 0.38)}})  # below 16.4
    assert "option" not in selection.depth_selection(tmp_path, study)["recipe"]


def test_the_study_config_gives_a_valid_sweep_per_stage(tmp_path):
    """configs/study_depth.yaml: every stage decodes into a sweep once a selection exists (the screen's lambdas)."""
    study = spec.load_depth(CONFIG)
    forms = [v["name"] for v in study["stages"]["screen"]["variants"]]
    sel = {
        "lambda": {f: 0.01 for f in forms},
        "complete": True,
        "recipe": {"variant": forms[-1], "lambda": 0.01, "tau": 0.18},
    }
    sizes = {}
    for stage in study["stages"]:
        cfg = sweeps.stage_sweep(study, stage, tmp_path, tmp_path / stage, sel)
        baselines, supervised = plan(cfg)
        sizes[stage] = len(supervised)
        # screening stages may be shorter; every stage whose rows are reported trains the study's iterations
        expected = study["stages"][stage].get("iters", study["iters"])
        assert cfg.train.iters == expected and (stage in sweeps.VALIDATION_STAGES or expected >= 10000)
    assert sizes["screen"] == 2 * 2 * len(forms) and sizes["final"] == 2 * len(forms)
    options = sweeps.stage_sweep(study, "options", tmp_path, tmp_path / "o", sel).variants
    assert sizes["options"] == len(options) and all(v.lambdas == [0.01] for v in options)
    # each option keeps the recipe's loss form and adds its own settings
    form = study["stages"]["screen"]["variants"][-1]["model"]["depth_loss"]
    assert {v.model["depth_loss"] for v in options} == {form}
    assert sizes["seeds"] == 2 * 2  # seeds 1 and 2 x (global, the recipe's tau)


def test_one_loader_reads_both_studies_committed_records():
    """Every committed record of both studies decodes into the protocol's RunResult with the study's fields, and
    writes back to what was read (less the reader's own `run` path; fold and commit named, null where not recorded)."""
    for folder in (COMMITTED, ROOT / "docs" / "results" / "study_answer_cpu"):
        for path in sorted(folder.glob("study_*.json")):
            raw = json.loads(path.read_text())["jobs"]
            loaded = records.stage_records(path.stem.removeprefix("study_"), folder)
            assert list(loaded) == list(raw) and raw
            for key, r in loaded.items():
                assert isinstance(r.result, RunResult) and r.machine == raw[key]["card"]
                assert (r.arm is None) == (folder == COMMITTED)  # the depth study's records have no arm
                back = r.to_json()
                assert back.pop("fold") is None and back.pop("commit") is None  # recorded since the fold axis
                kept = {k: v for k, v in back.items() if k in raw[key] or v is not None}
                assert kept == {k: v for k, v in raw[key].items() if k != "run"}


def test_show_prints_every_committed_record_of_each_stage(capsys):
    """The depth study's `show`: one table per stage, one row per committed job, its numbers the raw JSON's."""
    cli.main(["show", "--results", str(COMMITTED)])
    text = capsys.readouterr().out
    tables = dict(part.split("\n", 1) for part in text.split("## ")[1:])
    for path in sorted(COMMITTED.glob("study_*.json")):
        jobs = json.loads(path.read_text())["jobs"].values()
        table = tables[path.stem.removeprefix("study_")]
        rows = [line for line in table.splitlines() if line.startswith("| random") or line.startswith("| lidar")]
        assert len(rows) == len(jobs)
        for r in jobs:
            cells = (
                f"| {r['variant'] or 'RGB-only'} | " if r["tau"] is None else f"{r['tau']:.2f} | {r['lambda']:.3f} |"
            )
            assert any(
                cells in row and f"| {r['metrics']['psnr']:.3f} | {r['metrics']['ssim']:.3f} |" in row for row in rows
            )
    selected = json.loads(text[text.index("\n{") :])
    assert selected == json.loads(json.dumps(selection.depth_selection(COMMITTED, spec.load_depth(CONFIG))))
    assert selected["complete"] and selected["recipe"]["variant"] in selected["lambda"]


def test_the_run_loop_serves_the_depth_study_too(scene, tmp_path, monkeypatch):
    """`run` of configs/study_depth.yaml (smoke: 2 forms) through the one run loop: the screen on the validation copy,
    its records keyed by sweep label with the machine, commit and length; the selection it feeds to the next stage;
    a second call runs nothing."""
    from reliable_depth import sweep

    def run_local(cfg, baselines, supervised, deadline=None, on_done=None, log=print):
        calls.append((Path(cfg.scenes[0].data).name, len(baselines), len(supervised)))
        for job in baselines + supervised:
            folder = Path(job.run or job.baseline)
            folder.mkdir(parents=True, exist_ok=True)
            result = RunResult(job.scene, job.scene_path, job.method, job.seed, job.init, job.tau, job.lam or 0.0,
                               job.mask_kind, None, cfg.train.iters, {"psnr": 15 + (job.lam or 0), "depth_abs_rel": 0.4},
                               variant=job.variant, tau_setting="auto" if job.tau == "auto" else None)  # fmt: skip
            if job.tau == "auto":
                result.tau = 0.2
            write_json(folder / "result.json", result.record(folder / "result.json"))
            on_done(job, True)
        return {"wall_seconds": 0.0, "job_seconds": {j.label(): 1.0 for j in baselines + supervised}}

    calls = []
    monkeypatch.setattr(sweep, "run_local", run_local)
    monkeypatch.setattr(records, "prior_provenance", lambda baseline: {"prior_model": "net"})
    work, out = tmp_path / "work", tmp_path / "out"
    shutil.copytree(scene, work / "scene_quarter")
    argv = ["run", "--resolution", "quarter", "--smoke", "--iters", "4", "--work", str(work), "--out", str(out)]
    cli.main([*argv, "--results", str(tmp_path / "none"), "--stages", "screen", "validate"])
    # screen: 2 forms x 2 lambdas x 2 taus; validate: the recipe at 0.18 (the screen's training, found by the protocol's
    # keys in the shared folder) and auto
    assert calls == [("scene_quarter_val", 1, 8), ("scene_quarter_val", 1, 2)]
    screen = json.loads((out / "study_screen.json").read_text())
    assert screen["iters"] == 4 and screen["resolution"] == "quarter"
    job = next(r for k, r in screen["jobs"].items() if k.startswith("scene_quarter_val/") and r["variant"])
    assert job["card"] and job["iters"] == 4 and job["job_wall_seconds"] == 1.0 and "commit" in job
    sel = selection.depth_selection([out], spec.load_depth(CONFIG))
    assert sel["lambda"] == {"mse": 0.1, "l1": 0.1} and sel["recipe"]["tau"] in (1.0, 0.18, "auto")
    cli.main([*argv, "--results", str(tmp_path / "none"), "--stages", "screen", "validate"])
    assert len(calls) == 2
