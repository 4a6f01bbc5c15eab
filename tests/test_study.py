"""The study's machinery (experiments/study/, configs/study/answer.yaml): paired t-intervals, the arms and seeds of each
stage, resumability, the prior record of every result, the selection rules, `show` on the committed records, and the
folds and iters axes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from experiments.study import cli, records, report, scenes, selection, spec, sweeps
from experiments.study import fits as study_fits
from reliable_depth.io import read_json, write_json, write_npy
from reliable_depth.protocol.run import RunResult
from reliable_depth.sweep import plan

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("global", "tau 0.18", "tau auto", "high", "random")
"""An arm's rows at the paper's tau, in `show`'s order."""


@pytest.fixture(scope="module")
def answer():
    return spec.load_answer(ROOT / "configs" / "study" / "answer.yaml")


def write_result(job, metrics, chosen_tau=0.25, iters=1000):
    """The protocol's record of a finished job (result.json), as run_protocol writes it; `chosen_tau` for tau auto."""
    folder = Path(job.run or job.baseline)
    folder.mkdir(parents=True, exist_ok=True)
    auto = job.tau == "auto"
    result = RunResult(
        scene=job.scene,
        scene_path=job.scene_path,
        method=job.method,
        seed=job.seed,
        init=job.init,
        tau=chosen_tau if auto else job.tau,
        lam=job.lam or 0.0,
        mask_kind=job.mask_kind,
        mask_seed=job.mask_seed if job.mask_kind == "random" else None,
        iters=iters,
        metrics=metrics,
        tau_setting="auto" if auto else None,
        variant=job.variant,
    )
    write_json(folder / "result.json", result.record(folder / "result.json"))


def test_paired_t_interval_matches_scipy():
    rng = np.random.default_rng(0)
    a = {s: 15 + rng.normal() for s in range(10)}
    b = {s: a[s] - 0.3 + 0.2 * rng.normal() for s in range(10)}
    b[10] = 1.0  # a seed only one side has is not paired
    p = report.paired(a, b)
    ref = stats.ttest_rel([a[s] for s in range(10)], [b[s] for s in range(10)]).confidence_interval(0.95)
    assert p["n"] == 10 and p["seeds"] == list(range(10))
    assert (p["lo"], p["hi"]) == pytest.approx((ref.low, ref.high), rel=1e-12)
    known = report.t_interval([1.0, 2.0, 3.0])  # mean 2, sd 1, t(0.975, 2) = 4.3027
    assert known["mean"] == 2 and known["std"] == pytest.approx(1.0)
    assert known["hi"] - 2 == pytest.approx(4.302653 / np.sqrt(3), rel=1e-6)
    assert report.t_interval([0.5])["lo"] is None  # one pair: no interval


def _record(arm=None, **fields):
    """A study record as the run loop writes it: the protocol's RunResult of a model plus the study's arm."""
    result = dict(scene="s", scene_path="scene", method="splatfacto-masked", init="random", mask_kind="low")
    result.update(mask_seed=None, iters=1000, lam=0.1)
    result.update(fields)
    return records.Record(RunResult(**result), machine="cpu", arm=arm).to_json()


def _sel(answer, option=None):
    return {
        "lambda": {f["name"]: 0.1 for f in answer["forms"]},
        "recipe": {p: {"variant": "l1", "lambda": 0.1, "tau": 0.18} for p in answer["priors"]},
        "align_option": {"pydnet-kitti": option},
    }


def test_the_selection_reads_the_options_that_val_align_trained(tmp_path):
    """The CPU study's val-align trains each prior's own fit only: its taus are chosen once all of them ran, for
    every seed (an option val-align never trains must not hold the choice back)."""
    cpu = spec.load_answer(ROOT / "configs" / "study" / "answer_cpu.yaml")
    base = {"lambda": {"inverse-l1": 0.1}, "recipe": {"variant": "inverse-l1", "lambda": 0.1, "tau": "auto"}}
    psnr = {"pydnet-kitti": {1.0: 15.0, 0.18: 15.2, "auto": 15.1}, "pydnet-wild": {1.0: 15.3, 0.18: 15.0, "auto": 15.1}}
    jobs = {}
    for prior, cells in psnr.items():
        for tau, value in cells.items():
            for seed in (0, 1, 2):
                jobs[f"{prior}/{tau}/{seed}"] = _record(
                    arm={"prior": prior, "option": None, "views": "validation"},
                    variant="inverse-l1",
                    tau=0.24 if tau == "auto" else tau,
                    tau_setting="auto" if tau == "auto" else None,
                    seed=seed,
                    metrics={"psnr": value + 0.01 * seed, "depth_abs_rel": 0.4},
                )
    write_json(tmp_path / "study_val-align.json", {"stage": "val-align", "jobs": jobs, "calls": []})
    sel = selection.answer_selection(cpu, [tmp_path], base, "screen")
    assert sel["tau"] == {"pydnet-kitti": 0.18, "pydnet-wild": 1.0} and sel["prior"] == "pydnet-wild"
    assert sel["align_option"] == {"pydnet-kitti": None, "pydnet-wild": None}
    text = report.validation_text(cpu, tmp_path, "pydnet-kitti")  # what `show` prints beside the choice
    assert "| own fit | inverse-l1 | 0.18 | 3 | 15.210 | 0.400 | 15.20, 15.21, 15.22 |" in text
    del jobs["pydnet-wild/auto/2"]  # one seed short: no choice for that prior
    write_json(tmp_path / "study_val-align.json", {"stage": "val-align", "jobs": jobs, "calls": []})
    sel = selection.answer_selection(cpu, [tmp_path], base, "screen")
    assert sel["tau"] == {"pydnet-kitti": 0.18} and "not complete" in sel["how"]["align_option[pydnet-wild]"]
    # a prior not yet scored could still win: no recipe prior until every prior has its score
    assert "prior" not in sel and "not complete for pydnet-wild" in sel["how"]["prior"]


def test_arms_and_seeds_of_each_stage(answer, tmp_path):
    val = sweeps.stage_arms(answer, "val-align", _sel(answer))
    assert [(a.prior, a.option) for a in val] == [
        ("pydnet-kitti", None),
        ("pydnet-kitti", "bound-shift"),
        ("pydnet-kitti", "beyond-reach"),
        ("pydnet-wild", None),
        ("pydnet-wild", "beyond-reach"),  # bound_shift: the wild prior is fitted in depth space
    ]
    arms = sweeps.stage_arms(answer, "report", _sel(answer, "beyond-reach"))
    assert [(a.prior, a.option, a.iters, a.fold) for a in arms] == [
        ("pydnet-kitti", "beyond-reach", 10000, None),
        ("pydnet-wild", None, 10000, None),
    ]
    paper, recipe = sweeps.arm_sweeps(answer, arms[0], tmp_path / "scene", tmp_path / "w", _sel(answer, "beyond-reach"))
    assert paper.align.beyond_reach == 0.5 and paper.align.space == "disparity" and paper.align.fit == "robust"
    assert paper.seeds == [0, 1, 2, 3, 4] and paper.output == recipe.output  # one folder: one RGB-only per seed
    b, s = plan(paper)
    assert len(b) == 5 and sorted({(j.variant, j.tau, j.lam) for j in s}) == [
        ("paper-mse", 0.18, 0.1),
        ("paper-mse", 1.0, 0.1),
    ]
    b, s = plan(recipe)
    cells = {(j.tau, j.mask_kind) for j in s}
    assert len(s) == 25 and cells == {(1.0, "low"), (0.18, "low"), ("auto", "low"), (0.18, "high"), (0.18, "random")}
    more = sweeps.arm_sweeps(
        answer, sweeps.stage_arms(answer, "report-more", _sel(answer))[1], tmp_path, tmp_path, _sel(answer)
    )
    assert more[0].seeds == [5, 6, 7, 8, 9] and more[0].prior.checkpoint.name == "optimized_pydnet++.tflite"
    smoke = spec.load_answer(ROOT / "configs" / "study" / "answer.yaml", smoke=True)
    assert all(len(s["seeds"]) == 2 for s in smoke["stages"].values()) and len(smoke["forms"]) == 2


def test_packed_wild_maps_stand_in_for_weights_that_are_not_here(tmp_path):
    prior = {"backend": "pydnet", "checkpoint": str(tmp_path / "absent.tflite"), "name": "pydnet_wild"}
    assert sweeps.prior_on_this_machine(prior, tmp_path) == prior  # nothing packed: the config as it is
    write_json(tmp_path / "priors" / "pydnet_wild" / "prior.json", {})
    assert sweeps.prior_on_this_machine(prior, tmp_path) == {"backend": "precomputed", "name": "pydnet_wild"}


def _fake_run_local(calls, metrics=lambda cfg, job: {"psnr": 15.0 + job.seed, "depth_abs_rel": 0.4}):
    """sweep.run_local writing each job's result.json (`metrics(cfg, job)`) at once; `calls` gets (cfg, number of
    baselines, number of supervised jobs) per call."""

    def run_local(cfg, baselines, supervised, deadline=None, on_done=None, log=print):
        calls.append((cfg, len(baselines), len(supervised)))
        for job in baselines + supervised:
            write_result(job, metrics(cfg, job), iters=cfg.train.iters)
            on_done(job, True)
        return {"wall_seconds": 0.0}

    return run_local


def test_a_stage_skips_finished_jobs_and_max_groups_limits_a_call(scene, tmp_path, monkeypatch):
    from reliable_depth import sweep

    calls = []
    monkeypatch.setattr(sweep, "run_local", _fake_run_local(calls))
    monkeypatch.setattr(records, "prior_provenance", lambda baseline: {"prior_model": "net", "fit": "robust"})
    work = tmp_path / "work"
    shutil.copytree(scene, work / "scene_quarter")
    cpu = ROOT / "docs" / "results" / "study_cpu"
    argv = ["run", "--study", str(ROOT / "configs" / "study" / "answer.yaml"), "--smoke", "--stages", "report"]
    argv += ["--work", str(work), "--selection-from", str(cpu), "--results", str(tmp_path / "none")]
    cli.main([*argv, "--out", str(tmp_path / "o1"), "--max-groups", "1"])
    # one (arm, seed) group: its baseline with the paper's 2 rows, then (a no-op rerun of it) with the recipe's 5
    assert [c[1:] for c in calls] == [(1, 2), (1, 5)]
    cli.main([*argv, "--out", str(tmp_path / "o1")])
    assert [c[1:] for c in calls[2:]] == [
        (1, 2),
        (1, 5),
        (2, 4),
        (2, 10),
    ]  # the rest: seed 1 of one prior, both seeds of the other
    record = read_json(tmp_path / "o1" / "study_report.json")
    assert len(record["jobs"]) == 2 * 2 * 8
    cli.main([*argv, "--out", str(tmp_path / "o1")])
    assert len(calls) == 6  # nothing left to run
    job = next(r for r in record["jobs"].values() if r["variant"] == "inverse-l1")
    assert job["prior"] == {"prior_model": "net", "fit": "robust"} and job["arm"]["prior"] in (
        "pydnet-kitti",
        "pydnet-wild",
    )
    assert "recipe[pydnet-kitti]" in record["calls"][0]["selection"]["how"]


def test_prior_record_names_the_network_and_fit_of_a_job(tmp_path):
    from reliable_depth.alignment import align_scene
    from reliable_depth.io import write_image
    from reliable_depth.prior import image_inputs
    from reliable_depth.sweep import Job

    scene = tmp_path / "scene"
    rng = np.random.default_rng(0)
    for i in range(2):
        d = rng.uniform(3, 60, (30, 40))
        write_image(scene / "images" / f"{i:06d}.png", rng.integers(0, 256, (30, 40, 3), dtype=np.uint8))
        write_npy(scene / "priors" / "net" / f"{i:06d}.npy", (0.5 * d).astype(np.float32))
        write_npy(scene / "lidar_depth" / f"{i:06d}.npy", np.where(rng.random(d.shape) < 0.3, d, 0).astype(np.float32))
    write_json(scene / "transforms.json", {"frames": [{"file_path": f"images/{i:06d}.png"} for i in range(2)]})
    inputs = image_inputs(scene)
    record = {"backend": "pydnet", "model": "net-a", "checkpoint": "/w/a.tflite", "checkpoint_id": "c0ffee"}
    write_json(
        scene / "priors" / "net" / "prior.json", {**record, "sense": "depth", "status": "complete", "inputs": inputs}
    )
    align_scene(scene, prior="net", fit="robust", output="aligned/k1", beyond_reach=0.5)
    from reliable_depth.protocol.graph import Records

    base = tmp_path / "w" / "runs" / "s" / "m" / "random" / "seed0" / "rgb"
    job = Job("baseline", "s", str(scene), "splatfacto-masked", "random", 0, str(base))
    write_result(job, {"psnr": 15.0})
    align = {"key": "k", "files": {}, "outputs": {"depth_dir": "aligned/k1"}, "digest": "d", "seconds": 0.1}
    Records(base).put("align", align)  # what the protocol's align stage records
    rec = records.prior_provenance(base)
    assert (rec["prior_model"], rec["prior_checkpoint_id"], rec["backend"]) == ("net-a", "c0ffee", "pydnet")
    assert (rec["space"], rec["fit"], rec["beyond_reach"], rec["bound_shift"]) == ("depth", "robust", 0.5, False)
    assert rec["mae"] == pytest.approx(0.0, abs=1e-4) and rec["left_out_fraction"] == 0.0


EFFECT = {("paper-mse", 1.0): -0.2, ("paper-mse", 0.18): -0.1, ("high", 0.18): -0.3, ("random", 0.18): 0.1}
RECIPE = {1.0: 0.4, 0.18: 0.8, "auto": 0.6}


def _row_metrics(cfg, job):
    """Results with a known effect per row (over the same seed's RGB-only) and a small per-seed wobble."""
    if job.variant is None:
        effect, abs_rel = 0.0, 0.5
    elif job.variant == "paper-mse" or job.mask_kind in ("high", "random"):
        effect, abs_rel = EFFECT[(job.variant if job.variant == "paper-mse" else job.mask_kind, job.tau)], 0.4
    else:
        effect, abs_rel = RECIPE[job.tau], {1.0: 0.40, 0.18: 0.39, "auto": 0.42}[job.tau]
    wobble = 0.001 * (-1) ** job.seed * (1 + len(str(job.tau)))
    return {"psnr": 15.0 + 0.3 * job.seed + effect + wobble, "ssim": 0.5 + effect / 100, "depth_abs_rel": abs_rel}


def test_the_report_pairs_rows_by_seed_and_states_the_goal(scene, tmp_path, monkeypatch, capsys):
    from reliable_depth import sweep

    monkeypatch.setattr(sweep, "run_local", _fake_run_local([], _row_metrics))
    monkeypatch.setattr(records, "prior_provenance", lambda baseline: {"prior_model": "net", "fit": "robust"})
    work = tmp_path / "work"
    shutil.copytree(scene, work / "scene_quarter")
    cfg, cpu, out = ROOT / "configs" / "study" / "answer.yaml", ROOT / "docs" / "results" / "study_cpu", tmp_path / "o"
    argv = ["--study", str(cfg), "--selection-from", str(cpu), "--results", str(out)]
    cli.main(["run", *argv, "--smoke", "--stages", "report", "--work", str(work), "--out", str(out)])
    rep = report.answer_report(spec.load_answer(cfg), out)
    assert set(rep) == {"pydnet-kitti", "pydnet-wild"}
    recipe = read_json(out / "study_report.json")["jobs"]
    (form,) = {r["variant"] for r in recipe.values()} - {None, "paper-mse"}
    for entry in rep.values():
        want = ["RGB-only", "paper global", "paper tau 0.18"] + [f"{form} {k}" for k in KINDS]
        assert list(entry["rows"]) == want and all(c["seeds"] == [0, 1] for c in entry["rows"].values())
        c = entry["contrasts"]
        assert c[f"{form} tau 0.18 - {form} global (psnr)"]["mean"] == pytest.approx(0.4, abs=1e-9)
        assert c[f"{form} tau auto - RGB-only (psnr)"]["mean"] == pytest.approx(0.6, abs=1e-9)
        assert c[f"{form} global - RGB-only (psnr)"]["mean"] == pytest.approx(0.4, abs=1e-9)
        assert c[f"{form} global - RGB-only (ssim)"]["mean"] == pytest.approx(0.004, abs=1e-9)  # SSIM pairs too
        assert not any(k.endswith("(depth_rmse)") for k in c)  # a metric no record carries is not a contrast
        p = c[f"{form} tau auto - {form} global (psnr)"]
        ref = stats.t.interval(0.95, 1, loc=np.mean(p["per_seed"]), scale=stats.sem(p["per_seed"]))
        assert p["n"] == 2 and (p["lo"], p["hi"]) == pytest.approx(ref, rel=1e-9)
        assert entry["rows"][f"{form} tau auto"]["chosen_tau"] == [0.25, 0.25]
        assert entry["goal"][f"{form} tau 0.18"] == {"met": True, "fails": [], "own_global": f"{form} global"}
        auto = entry["goal"][f"{form} tau auto"]
        assert not auto["met"] and auto["fails"][-1].startswith("AbsRel")
        # the paper's arm against its own global run, the ablation against the low-error mask of the same tau
        assert c["paper tau 0.18 - paper global (psnr)"]["mean"] == pytest.approx(0.1, abs=1e-9)
        assert c["paper global - RGB-only (psnr)"]["mean"] == pytest.approx(-0.2, abs=1e-9)
        assert c[f"{form} tau 0.18 - {form} high (psnr)"]["mean"] == pytest.approx(1.1, abs=1e-9)
        assert c[f"{form} tau 0.18 - {form} random (psnr)"]["mean"] == pytest.approx(0.7, abs=1e-9)
        assert entry["goal"]["paper tau 0.18"]["fails"] == [
            "vs RGB-only -0.100 dB (CI " + "{lo:+.3f} .. {hi:+.3f})".format(**c["paper tau 0.18 - RGB-only (psnr)"]),
            "vs paper global +0.100 dB (CI "
            + "{lo:+.3f} .. {hi:+.3f})".format(**c["paper tau 0.18 - paper global (psnr)"]),
        ]
    first = report.answer_report(spec.load_answer(cfg), out, seeds=[1])["pydnet-kitti"]
    assert all(c["seeds"] == [1] for c in first["rows"].values())
    name = f"{form} tau 0.18 - {form} global (psnr)"
    assert first["contrasts"][name]["per_seed"] == [c[name]["per_seed"][1]]
    cli.main(["show", *argv])
    text = capsys.readouterr().out
    assert f"| {form} tau 0.18 - RGB-only (psnr) | 2 | +0.800 |" in text and f"{form} tau 0.18: met" in text
    assert f"{form} tau auto: not met: vs {form} global +0.200 dB" in text
    assert f"AbsRel +0.020 over {form} global's" in text
    # a second recipe's rows (the full rule naming another form later) are their own arm, never mixed with the first
    extra = {}
    for key, r in recipe.items():
        if r["variant"] == form:
            extra[key + "-other"] = {
                **r,
                "variant": "other",
                "metrics": {**r["metrics"], "psnr": r["metrics"]["psnr"] + 1},
            }
    # two RGB-only models trained again under other code: one reproduces its metrics exactly, one does not
    rgb = sorted(k for k, r in recipe.items() if r["variant"] is None and r["arm"]["prior"] == "pydnet-kitti")
    extra[rgb[0]] = {**recipe[rgb[0]], "code": {"source": "other"}}
    nudged = {**recipe[rgb[1]]["metrics"], "psnr": recipe[rgb[1]]["metrics"]["psnr"] + 1e-6}
    extra[rgb[1]] = {**recipe[rgb[1]], "code": {"source": "other"}, "metrics": nudged}
    write_json(out / "study_report-more.json", {"stage": "report-more", "jobs": extra, "calls": []})
    both = report.answer_report(spec.load_answer(cfg), out)["pydnet-kitti"]
    assert both["code_twins"] == {"jobs": 2, "bit_identical": 1} and len(both["code"]) == 2
    assert both["contrasts"][name] == rep["pydnet-kitti"]["contrasts"][name]
    # (the later stage's RGB-only record pairs: the nudged one moves this mean by 1e-6 / 2)
    assert both["contrasts"]["other global - RGB-only (psnr)"]["mean"] == pytest.approx(1.4, abs=1e-5)
    assert both["contrasts"]["other tau 0.18 - other global (psnr)"]["mean"] == pytest.approx(0.4, abs=1e-9)
    assert [r for r in both["rows"] if r.startswith("other ")] == [f"other {k}" for k in KINDS]
    cli.main(["figure", "--study", str(cfg), "--results", str(out), "--out", str(tmp_path / "ci.png")])
    assert (tmp_path / "ci.png").stat().st_size > 10_000


def test_the_validation_scene_is_a_copy_whose_outputs_stay_inside_it(scene, tmp_path):
    """Held-out training views become its test split; its folders are copies (the stages write into the scene: an
    output reached through a link into the test scene is refused by the stage graph), also where an earlier
    version left links."""
    from reliable_depth.protocol.graph import Roots

    test = tmp_path / "scene"
    shutil.copytree(scene, test)
    write_npy(test / "priors" / "pydnet" / "000000.npy", np.ones((2, 2), np.float32))
    val = tmp_path / "scene_val"
    val.mkdir()
    (val / "priors").symlink_to((test / "priors").resolve())  # what the earlier version made
    scenes.validation_scene(test, val)
    meta, held = read_json(val / "transforms.json"), read_json(test / "transforms.json")["train_filenames"]
    assert meta["test_filenames"] == [held[i] for i in scenes.HELD_OUT_POSITIONS]
    assert set(meta["train_filenames"]) == set(held) - set(meta["test_filenames"])
    assert not [p for p in val.rglob("*") if p.is_symlink()]
    assert Roots(run=tmp_path / "run", scene=val).label(val / "priors" / "pydnet" / "000000.npy") == (
        "scene:priors/pydnet/000000.npy"
    )
    write_npy(val / "priors" / "pydnet" / "000000.npy", np.zeros((2, 2), np.float32))
    assert np.load(test / "priors" / "pydnet" / "000000.npy").sum() == 4  # the test scene's file is untouched


def test_the_recommended_recipe_is_what_the_studys_rules_chose():
    """configs/recommended.yaml follows the committed CPU study's selection (validation views only): its prior, the
    prior's fit, the loss form and lambda, and the chosen tau beside the global run."""
    from reliable_depth.sweep import load_sweep_config

    cpu = spec.load_answer(ROOT / "configs" / "study" / "answer_cpu.yaml")
    screen = ROOT / "docs" / "results" / "study_cpu"
    base = selection.depth_selection([screen], spec.load_depth(ROOT / spec.STUDY))
    sel = selection.answer_selection(cpu, [ROOT / "docs" / "results" / "study_answer_cpu"], base, str(screen))
    prior = sel["prior"]
    recipe = load_sweep_config(ROOT / "configs" / "recommended.yaml")
    assert prior == "pydnet-kitti" and recipe.prior.checkpoint is None  # the shipped network
    align = cpu["priors"][prior]["align"]
    assert (recipe.align.space, recipe.align.fit) == (align["space"], align["fit"])
    assert sel["align_option"][prior] is None and not recipe.align.bound_shift and recipe.align.beyond_reach is None
    assert [v.model["depth_loss"] for v in recipe.variants] == [sel["recipe"][prior]["variant"]]
    assert recipe.lambdas == [sel["recipe"][prior]["lambda"]]
    assert recipe.taus == sorted({1.0, sel["tau"][prior]}, key=lambda t: -t) and recipe.inits == cpu["inits"]


def test_fits_rechooses_each_priors_fit_on_the_training_frames_alone(tmp_path, capsys):
    """`study fits`: every (space, fit) of the shipped prior aligned on the study's scene, scored apart on the training
    and the test frames; the lowest training-frame MAE is named (the choice without the test frames)."""
    import argparse

    cpu = spec.load_answer(ROOT / "configs" / "study" / "answer_cpu.yaml")
    cpu["priors"] = {"pydnet-kitti": cpu["priors"]["pydnet-kitti"]}
    args = argparse.Namespace(work=tmp_path / "w", packed=tmp_path / "none" / "scene", resolution=None, smoke=True,
                              out=tmp_path / "fits.json")  # fmt: skip
    study_fits.fits(args, cpu)
    rec = read_json(tmp_path / "fits.json")
    meta = read_json(tmp_path / "w" / "scene_quarter" / "transforms.json")
    assert rec["test_frames"] == sorted(Path(f).stem for f in meta["test_filenames"]) and len(rec["test_frames"]) == 3
    fits = rec["priors"]["pydnet-kitti"]["fits"]
    assert set(fits) == {f"{a}/{b}" for a, b in study_fits.FITS}
    assert all(0 < c[s]["mae"] < 80 for c in fits.values() for s in ("train", "test"))
    assert len({round(c["train"]["mae"], 6) for c in fits.values()}) == 4  # four different fits, not one
    best = rec["priors"]["pydnet-kitti"]["lowest_train_mae"]
    assert fits[best]["train"]["mae"] == min(c["train"]["mae"] for c in fits.values())
    assert f"lowest MAE on the training frames: {best}" in capsys.readouterr().out


@pytest.mark.parametrize("seeds", [[], ["--seeds", "0", "1", "2", "3", "4"]], ids=["all seeds", "seeds 0-4"])
def test_show_reproduces_the_committed_tables_of_docs_study_md(seeds, capsys):
    """`show` on the committed records prints, digit for digit, what docs/study.md reports: every table as one block,
    every prior's heading, code line and goal verdict."""
    doc = (ROOT / "docs" / "study.md").read_text()
    argv = ["show", "--study", str(ROOT / "configs" / "study" / "answer_cpu.yaml")]
    argv += ["--results", str(ROOT / "docs" / "results" / "study_answer_cpu")]
    cli.main([*argv, "--selection-from", str(ROOT / "docs" / "results" / "study_cpu"), *seeds])
    text = capsys.readouterr().out
    blocks = [b for b in text.split("\n\n") if b.startswith("|")]
    lines = [line for line in text.splitlines() if line.startswith(("## ", "code (", "goal ("))]
    assert len(blocks) == 6 and len(lines) == 2 + 2 + 10  # per prior: rows, contrasts, validation; 10 masked rows
    for part in blocks + lines:
        assert part in doc, part.splitlines()[0]


def test_a_row_says_its_real_tau_and_pairs_with_its_own_global_run(tmp_path):
    """A fixed tau other than the paper's is its own row ("l1 tau 0.14"), contrasted with the arm's global run and
    with RGB-only, and judged by the goal; the high/random ablation pairs with the low-error mask of its tau."""
    cfg = spec.load_answer(ROOT / "configs" / "study" / "answer_cpu.yaml")
    arm = {"stage": "report", "prior": "pydnet-kitti", "option": None, "views": "test"}
    jobs = {}
    for seed in (0, 1, 2):
        for name, tau, kind, lam, gain in [
            ("rgb", None, None, 0.0, 0.0),
            ("g", 1.0, "low", 0.1, 0.2),
            ("t14", 0.14, "low", 0.1, 0.5 + 0.01 * seed),
            ("t18", 0.18, "low", 0.1, 0.3),
            ("hi", 0.14, "high", 0.1, 0.1),
        ]:
            metrics = {"psnr": 15.0 + 0.1 * seed + gain, "ssim": 0.5, "depth_abs_rel": 0.4 - gain / 10}
            jobs[f"{name}/{seed}"] = _record(arm, variant=None if tau is None else "l1", tau=tau, mask_kind=kind,
                                             lam=lam, seed=seed, metrics=metrics)  # fmt: skip
    write_json(tmp_path / "study_report.json", {"stage": "report", "jobs": jobs, "calls": []})
    entry = report.answer_report(cfg, tmp_path)["pydnet-kitti"]
    assert list(entry["rows"]) == ["RGB-only", "l1 global", "l1 tau 0.18", "l1 tau 0.14", "l1 high"]
    c = entry["contrasts"]
    assert c["l1 tau 0.14 - l1 global (psnr)"]["mean"] == pytest.approx(0.31, abs=1e-9)
    assert c["l1 tau 0.14 - RGB-only (psnr)"]["per_seed"] == pytest.approx([0.5, 0.51, 0.52])
    assert c["l1 tau 0.14 - l1 high (psnr)"]["mean"] == pytest.approx(0.41, abs=1e-9)
    assert "l1 tau 0.18 - l1 high (psnr)" not in c  # the ablation ran at tau 0.14
    assert set(entry["goal"]) == {"l1 tau 0.18", "l1 tau 0.14"}
    assert entry["goal"]["l1 tau 0.14"]["own_global"] == "l1 global"


# ---------------------------------------------------------------------------------------------------------------
# Issue 31's axes: folds (fold k: every 5th sparse frame from k is a test view) and iters (training lengths), arms fixed
# in the YAML; contrasts paired by (fold, seed); a fold's test views never reach its trainings, mask or selection.

FOLDS_STUDY = """
name: folds_test
iters: {iters}
folds: {folds}
resolution: quarter
priors:
  pydnet-kitti: {{prior: {{backend: pydnet}}, align: {{space: disparity, fit: robust}}}}
stages:
  report:
    views: test
    seeds: {seeds}
    parts:
      - variants:
          - {{name: mse, model: {{depth_loss: mse}}, lambdas: [0.1]}}
          - {{name: l1, model: {{depth_loss: l1}}, lambdas: [0.1]}}
        taus: {taus}
inits: [random]
train: {{save_every: 1000, random_points: {points}}}
executor: local-gpus
jobs_per_gpu: 1
"""
FORM_EFFECT = {("mse", 1.0): 0.2, ("mse", 0.18): 0.5, ("l1", 1.0): 0.1, ("l1", 0.18): 0.4}


def _config(tmp_path: Path, iters="[4, 6]", folds="[0, 3]", seeds="[0, 1]", taus="[1.0, 0.18]", points=2000) -> Path:
    path = tmp_path / "folds.yaml"
    path.write_text(FOLDS_STUDY.format(iters=iters, folds=folds, seeds=seeds, taus=taus, points=points))
    return path


def test_a_fold_is_the_sparse_frames_with_every_fifth_from_k_held_out(scene, tmp_path):
    meta = read_json(scene / "transforms.json")
    frames = sorted(meta["train_filenames"] + meta["test_filenames"])
    held = set()
    for k in range(5):
        fold = scenes.fold_scene(scene, k, tmp_path / f"fold{k}")
        split = read_json(fold / "transforms.json")
        assert split["test_filenames"] == frames[k::5] and not set(split["test_filenames"]) & set(
            split["train_filenames"]
        )
        assert sorted(split["train_filenames"] + split["test_filenames"]) == frames
        # its selection's views: the validation copy holds out 2 of the fold's own training views
        val = read_json(scenes.validation_scene(fold, tmp_path / f"fold{k}_val") / "transforms.json")
        assert set(val["train_filenames"]) | set(val["test_filenames"]) <= set(split["train_filenames"])
        held |= set(split["test_filenames"])
    assert held == set(frames)  # every sparse frame a test view once
    assert read_json(scenes.fold_scene(scene, 4, tmp_path / "own") / "transforms.json")["test_filenames"] == sorted(
        meta["test_filenames"]
    )  # fold 4 is the prepared split (every 5th kept frame, 1-based)
    with pytest.raises(SystemExit, match="fold 5"):
        scenes.fold_scene(scene, 5, tmp_path / "bad")


def test_a_fold_copy_is_the_scene_prepare_kitti_makes_with_its_test_offset(tmp_path):
    """The fold hook's copy of the prepared scene and `prepare-kitti --test-offset K` agree to the byte (every file,
    transforms.json with its recorded split included): the study's folds are that command's scenes."""
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import SplitSpec, prepare_kitti

    # A scene of its own: the session's `scene` gathers other tests' outputs (a lock file, priors), which a copy keeps.
    scene = tmp_path / "base"
    prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=2, test_every=5), 2, max_points=3000)
    made = read_json(scene / "transforms.json")["reliable_depth"]
    for k in (0, 2):
        split = SplitSpec(**{**made["split"], "test_offset": k})
        prepared = tmp_path / f"prepared{k}"
        prepare_kitti(
            BUNDLED_ROOT, BUNDLED_SEQUENCE, prepared, split, made["downscale"], max_points=made["num_seed_points"]
        )
        copy = scenes.fold_scene(scene, k, tmp_path / f"copy{k}")
        files = sorted(p.relative_to(prepared) for p in prepared.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(copy) for p in copy.rglob("*") if p.is_file()) and files
        assert all((prepared / f).read_bytes() == (copy / f).read_bytes() for f in files)


def _fold_metrics(cfg, job):
    """A known effect per (form, tau) over the same (length, fold, seed)'s RGB-only model."""
    fold = int(Path(job.scene_path).name.split("fold")[1])
    effect = FORM_EFFECT[(job.variant, job.tau)] if job.variant else 0.0
    psnr = 15.0 + 0.1 * job.seed + 0.3 * fold + effect + 0.01 * cfg.train.iters
    return {"psnr": psnr, "ssim": 0.5, "depth_abs_rel": 0.4 - effect / 10}


def test_folds_and_lengths_are_axes_of_the_run_the_records_and_the_report(scene, tmp_path, monkeypatch):
    from reliable_depth import sweep

    seen = []
    monkeypatch.setattr(sweep, "run_local", _fake_run_local(seen, _fold_metrics))
    monkeypatch.setattr(records, "prior_provenance", lambda baseline: {"prior_model": "net", "fit": "robust"})
    cfg, out, work = _config(tmp_path), tmp_path / "out", tmp_path / "work"
    shutil.copytree(scene, work / "scene_quarter")
    argv = ["run", "--study", str(cfg), "--stages", "report", "--work", str(work), "--out", str(out)]
    cli.main([*argv, "--results", str(out), "--device", "cpu"])
    # one arm per (length, fold): its own fold scene, its own RGB-only model per seed, 4 supervised runs per seed
    assert sorted((Path(c.scenes[0].data).name, c.train.iters, b, s) for c, b, s in seen) == [
        (f"scene_quarter_fold{k}", n, 2, 8) for k in (0, 3) for n in (4, 6)
    ]
    for c, *_ in seen:
        data = Path(c.scenes[0].data)
        k = int(data.name.split("fold")[1])
        split = read_json(data / "transforms.json")
        assert split["test_filenames"] == sorted(split["test_filenames"] + split["train_filenames"])[k::5]
    jobs = read_json(out / "study_report.json")["jobs"]
    assert len(jobs) == 2 * 2 * 2 * 5
    assert {(r["fold"], r["iters"]) for r in jobs.values()} == {(k, n) for k in (0, 3) for n in (4, 6)}
    assert all(r["card"] and r["commit"] != "" and r["arm"]["prior"] == "pydnet-kitti" for r in jobs.values())
    rep = report.answer_report(spec.load_answer(cfg), out)
    assert list(rep) == ["pydnet-kitti, 4 iterations", "pydnet-kitti, 6 iterations"]
    for entry in rep.values():
        assert list(entry["rows"]) == ["RGB-only", "l1 global", "l1 tau 0.18", "mse global", "mse tau 0.18"]
        p = entry["contrasts"]["mse tau 0.18 - mse global (psnr)"]
        assert p["n"] == 4 and p["seeds"] == [(0, 0), (0, 1), (3, 0), (3, 1)]  # paired by (fold, seed)
        assert p["mean"] == pytest.approx(0.3, abs=1e-9) and p["std"] == pytest.approx(0.0, abs=1e-9)
        assert entry["contrasts"]["l1 tau 0.18 - RGB-only (psnr)"]["mean"] == pytest.approx(0.4, abs=1e-9)
    assert "arms are fixed" in read_json(out / "study_report.json")["calls"][0]["selection"]["how"]["recipe"]
    calls = len(seen)
    cli.main([*argv, "--results", str(out), "--device", "cpu"])
    assert len(seen) == calls  # every job finished: nothing runs again


def test_plan_counts_every_length_and_fold(tmp_path, capsys):
    cli.main(["plan", "--study", str(_config(tmp_path)), "--jobs-per-gpu", "4"])
    lines = capsys.readouterr().out.splitlines()
    # 2 lengths x 2 folds x 2 seeds: 8 RGB-only models, 32 supervised runs
    assert lines[0] == "report: 32 supervised + 8-8 RGB-only trainings (4, 6 iterations), about 10 rounds of 4 at once"
    assert lines[-1] == "total: about 40 trainings"


def test_a_folds_test_views_never_reach_its_trainings_or_its_mask(scene, tmp_path):
    """A real (tiny) run of fold 1: the RGB-only and the supervised model train on the fold's scene, whose training
    split leaves the fold's test views out, and the mask has exactly the fold's training views."""
    cfg, out, work = (
        _config(tmp_path, iters="[4]", folds="[1]", seeds="[0]", taus="[0.5]", points=300),
        tmp_path / "o",
        tmp_path / "w",
    )
    shutil.copytree(scene, work / "scene_quarter")
    argv = ["run", "--study", str(cfg), "--stages", "report", "--work", str(work), "--out", str(out)]
    cli.main([*argv, "--results", str(out), "--device", "cpu", "--jobs-per-gpu", "1"])
    jobs = read_json(out / "study_report.json")["jobs"]
    fold = work / "scene_quarter_fold1"
    split = read_json(fold / "transforms.json")
    test = {Path(f).stem for f in split["test_filenames"]}
    assert len(jobs) == 3 and {r["fold"] for r in jobs.values()} == {1}
    for key, r in jobs.items():
        result = out.parent / "w" / key.split("/", 1)[0]  # the arm's sweep folder
        assert result.is_dir() and r["prior"]["prior_model"]  # the provenance read from the run's own records
        folder = next(result.rglob("result.json")).parent
        assert (folder / r["scene_path"]).resolve() == fold.resolve()  # trained and evaluated on the fold's scene
        if r["mask_name"]:
            mask = {p.stem for p in (fold / "masks" / r["mask_name"]).glob("*.png")}
            assert mask == {Path(f).stem for f in split["train_filenames"]} and not mask & test
