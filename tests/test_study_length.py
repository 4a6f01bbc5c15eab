"""Issue 31's length study (configs/study/length.yaml, docs/study_length_plan.md) at tiny sizes: its config is the
plan's, every fold's scene is `prepare-kitti --test-offset K --between`'s, the length axis gives one report section
per length with each mask cut from the RGB-only model of its own length, and every model is also evaluated on the
15 between frames (once per checkpoint content) with the plan's diagnostics in its record."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from experiments.study import cli, extras, report, scenes, spec
from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.kitti import SplitSpec, prepare_kitti
from reliable_depth.io import read_json
from reliable_depth.masks import mask_record

ROOT = Path(__file__).resolve().parents[1]
BETWEEN = [f"images/{i:06d}.png" for i in range(1, 30, 2)]
"""The bundled fragment's 15 raw frames that the subsample skips."""
TINY = """
name: length_test
iters: [4, 6]
folds: [2]
resolution: quarter
between: true
diagnostics: true
priors:
  pydnet-kitti: {prior: {backend: pydnet}, align: {space: disparity, fit: robust}}
stages:
  len-4: {views: test, iters: 4, seeds: [0], parts: [&l1 {variants: [{name: l1, model: {depth_loss: l1}, lambdas: [0.1]}], taus: [0.5]}]}
  len-6: {views: test, iters: 6, seeds: [0], parts: [*l1]}
inits: [random]
train: {save_every: 1000, random_points: 300}
executor: local-gpus
jobs_per_gpu: 1
"""


def _between_scene(out: Path, **split) -> Path:
    """The bundled frames at 155x46 with the between frames, as the study prepares its base scene."""
    spec_ = SplitSpec(**scenes.SPARSE, between=True, **split)
    prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, out, spec_, downscale=4, max_points=500)
    return out


def test_the_config_is_the_plans():
    """configs/study/length.yaml: PyDNet-KITTI (disparity, robust), 621x187, random init 10,000, 5 folds x 2 seeds,
    lambda 0.1, the plan's arms per length (tau auto at 10,000 as its own stage), the between frames and the
    diagnostics on; the old sweep configs are gone."""
    study = spec.load_answer(ROOT / "configs" / "study" / "length.yaml")
    assert study["priors"] == {"pydnet-kitti": {"prior": {"backend": "pydnet"},
                                                "align": {"space": "disparity", "fit": "robust"}}}  # fmt: skip
    assert (study["resolution"], study["between"], study["diagnostics"]) == ("half", True, True)
    assert (
        study["train"]["random_points"] == 10000 and study["inits"] == ["random"] and study["folds"] == [0, 1, 2, 3, 4]
    )
    arms = {}
    for name, stage in study["stages"].items():
        if name == "mip-1000":
            continue  # the plan's Mip-NeRF-360 section: tests/test_study_method.py
        assert stage["views"] == "test" and stage["seeds"] == [0, 1]
        for part in stage["parts"]:
            for v in part["variants"]:
                v = study["paper"] if v == "paper" else v
                assert v["lambdas"] == [0.1]
                arms.setdefault(stage["iters"], set()).update((v["model"]["depth_loss"], t) for t in part["taus"])
    pairs = {(f, t) for f in ("mse", "l1", "inverse-l1") for t in (1.0, 0.18)}
    assert arms == {3000: pairs | {("l1", "auto")}, 10000: pairs | {("l1", "auto")}, 1000: pairs | {("l1", "auto")}}
    assert study["stages"]["len-10000-auto"]["parts"] == [{"variants": [study["stages"]["len-3000"]["parts"][1]
                                                                        ["variants"][0]], "taus": ["auto"]}]  # fmt: skip
    assert not (ROOT / "configs" / "study" / "length").exists()


def test_every_fold_is_prepare_kittis_scene_with_the_same_30_frames(tmp_path):
    """fold_scene of the between-prepared base equals `prepare-kitti --test-offset K --between` byte for byte, and
    every fold lists the same 30 frames (so nerfstudio normalises their poses alike) and the same 15 between frames."""
    base = _between_scene(tmp_path / "base")
    frames = None
    for k in (0, 3):
        prepared = _between_scene(tmp_path / f"prepared{k}", test_offset=k)
        copy = scenes.fold_scene(base, k, tmp_path / f"copy{k}")
        files = sorted(p.relative_to(prepared) for p in prepared.rglob("*") if p.is_file())
        assert files and files == sorted(p.relative_to(copy) for p in copy.rglob("*") if p.is_file())
        assert all((prepared / f).read_bytes() == (copy / f).read_bytes() for f in files)
        meta = read_json(copy / "transforms.json")
        assert meta["between_filenames"] == BETWEEN and len(meta["test_filenames"]) == 3
        assert not set(BETWEEN) & set(meta["train_filenames"] + meta["test_filenames"])
        listed = [f["file_path"] for f in meta["frames"]]
        assert len(listed) == 30 and listed == (frames or listed)
        frames = listed


def _dataparser(config_path: Path):
    """The dataparser a run config sets up (its scene from the datamanager, as nerfstudio's setup passes it)."""
    import yaml

    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    parser = config.pipeline.datamanager.dataparser
    parser.data = config.pipeline.datamanager.data
    return parser.setup()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A real run of the tiny length study: 2 lengths (4, 6 iterations) x fold 2 x seed 0, RGB-only and L1 tau 0.5."""
    tmp = tmp_path_factory.mktemp("length")
    work, out, cfg = tmp / "work", tmp / "out", tmp / "length.yaml"
    cfg.write_text(TINY)
    _between_scene(work / "scene_quarter_between")
    argv = ["run", "--study", str(cfg), "--stages", "len-4", "len-6", "--work", str(work), "--out", str(out)]
    argv += ["--results", str(out), "--device", "cpu", "--jobs-per-gpu", "1", "--budget-s", "7200"]
    cli.main(argv)
    return {"argv": argv, "work": work, "out": out, "study": spec.load_answer(cfg)}


def _jobs(run) -> dict:
    return {
        k: r for stage in ("len-4", "len-6") for k, r in read_json(run["out"] / f"study_{stage}.json")["jobs"].items()
    }


def _folder(run, key: str) -> Path:
    """A record's model folder below the arm's sweep folder (its key: ARM/LABEL)."""
    arm, label = key.split("/", 1)
    return run["work"] / arm / "runs" / label


def test_two_lengths_are_two_sections_and_each_mask_is_cut_from_its_own_lengths_rgb_model(tiny_run):
    jobs = _jobs(tiny_run)
    assert sorted((r["iters"], str(r["variant"])) for r in jobs.values()) == [
        (4, "None"),
        (4, "l1"),
        (6, "None"),
        (6, "l1"),
    ]
    assert {r["fold"] for r in jobs.values()} == {2}
    rep = report.answer_report(tiny_run["study"], tiny_run["out"])
    assert list(rep) == ["pydnet-kitti, 4 iterations", "pydnet-kitti, 6 iterations"]
    fold = tiny_run["work"] / "scene_quarter_between_fold2"
    masks = set()
    for key, r in jobs.items():
        if r["variant"] is None:
            continue
        rgb = _folder(tiny_run, key).parent / "rgb"  # the RGB-only model of the same arm: length, fold and seed
        assert key.startswith(f"test-{r['iters']}-fold2-") and (rgb / "result.json").exists()
        cut_from = Path(mask_record(fold, r["mask_name"])["checkpoint"])
        assert cut_from.resolve() == extras.checkpoint_of(rgb).resolve()
        masks.add(r["mask_name"])
    assert len(masks) == 2  # one mask per length


def test_every_model_carries_its_between_metrics_and_diagnostics(tiny_run):
    """Each record's `between`: the protocol's evaluation of its checkpoint on the 15 between frames (the copied
    config's test split is exactly them), beside its fold-view metrics; `diagnostics`: Gaussians, the RGB-only
    model's training-view metrics over its 12 views, the mask's coverage and the prior's error inside vs outside."""
    from reliable_depth.protocol.graph import file_hash

    for key, r in _jobs(tiny_run).items():
        folder = _folder(tiny_run, key)
        b, d = r["between"], r["diagnostics"]
        assert b["frames"] == 15 and b["psnr"] > 0 and b["depth_abs_rel"] > 0 and b["psnr"] != r["metrics"]["psnr"]
        assert b["checkpoint_sha256"] == file_hash(extras.checkpoint_of(folder)) == d["checkpoint_sha256"]
        parser = _dataparser(extras.model_config(folder))
        between = _dataparser(extras.model_config(folder).with_name(extras.BETWEEN_CONFIG))
        assert [f"images/{p.name}" for p in between.get_dataparser_outputs("test").image_filenames] == BETWEEN
        assert len(parser.get_dataparser_outputs("test").image_filenames) == 3  # the original config: the fold views
        assert d["gaussians"] > 0
        if r["variant"] is None:
            assert d["train_views"]["views"] == 12 and d["train_views"]["psnr"] > 0
        else:
            m = d["mask"]
            assert m["tau"] == 0.5 and 0 < m["coverage"] <= 1 and m["n_inside"] + m["n_outside"] > 0
            assert all(m[k] is None or m[k] >= 0 for k in ("mae_in", "mae_out", "abs_rel_in", "abs_rel_out"))
    text = report.entry_text(
        "x", report.answer_report(tiny_run["study"], tiny_run["out"])["pydnet-kitti, 4 iterations"]
    )
    assert text.index("| row | (fold, seed)") < text.index("the between frames (15 frames") < text.index("diagnostics")


def test_a_rerun_evaluates_nothing_again_and_an_edited_checkpoint_is_evaluated_afresh(tiny_run, monkeypatch):
    from reliable_depth import sweep
    from reliable_depth.protocol import training

    calls = []
    evaluate = training.evaluate
    monkeypatch.setattr(training, "evaluate", lambda *a, **k: calls.append(a) or evaluate(*a, **k))
    monkeypatch.setattr(sweep, "run_local", lambda *a, **k: pytest.fail("a finished job trained again"))
    cli.main(tiny_run["argv"])
    assert calls == []  # every between record is of the current checkpoint
    key = next(k for k, r in _jobs(tiny_run).items() if r["variant"] == "l1" and r["iters"] == 6)
    ckpt = extras.checkpoint_of(_folder(tiny_run, key))
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    state["pipeline"]["_model.gauss_params.means"] += 0.05
    torch.save(state, ckpt)
    cli.main(tiny_run["argv"])
    assert len(calls) == 1 and Path(calls[0][0]).name == extras.BETWEEN_CONFIG
    record = _jobs(tiny_run)[key]
    from reliable_depth.protocol.graph import file_hash

    assert record["between"]["checkpoint_sha256"] == file_hash(ckpt) == record["diagnostics"]["checkpoint_sha256"]
    images = tiny_run["work"] / "between_images"
    shutil.rmtree(images, ignore_errors=True)
    (_folder(tiny_run, key) / extras.BETWEEN_JSON).unlink()
    extras.between_metrics(_folder(tiny_run, key), images)
    assert len({p.name.rsplit("_", 1)[1] for p in images.glob("eval_img_*.png")}) == 15  # one render per frame


def _entry(iters: int, units: int, gain: float, method: str = "splatfacto-masked") -> dict:
    rows = {"RGB-only": {"seeds": list(range(units))}, "l1 global": {"seeds": list(range(units))}}
    ci = {"mean": gain, "lo": gain - 0.2, "hi": gain + 0.2, "n": units}
    return {"iters": iters, "method": method, "rows": rows, "contrasts": {"l1 global - RGB-only (psnr)": ci}}


def test_the_recommendation_rule_reads_the_longest_complete_length():
    """The plan's rule: the longest length with every (fold, seed) pair of every row; a longer one still running
    (fewer pairs) or another backbone's entry does not count; the gain's interval must lie above 0."""
    rep = {"a": _entry(1000, 10, -0.5), "b": _entry(3000, 10, 0.3), "c": _entry(10000, 4, -1.0),
           "d": _entry(30000, 10, -1.0, "mipnerf360-masked")}  # fmt: skip
    rule = report.recommendation(rep, "l1 global", 10)
    assert rule["iters"] == 3000 and rule["passes"] and rule["contrast"]["mean"] == 0.3
    rep["b"] = _entry(3000, 10, 0.1)  # interval -0.1 .. +0.3: spans 0
    assert report.recommendation(rep, "l1 global", 10) == {"iters": 3000, "contrast": rep["b"]["contrasts"][
        "l1 global - RGB-only (psnr)"], "passes": False}  # fmt: skip
    assert report.recommendation({"c": _entry(10000, 4, 1.0)}, "l1 global", 10)["iters"] is None


def test_the_recommended_recipe_passes_the_rule_on_the_committed_length_study():
    """configs/recommended.yaml's recipe (its loss form at its lambda and tau) passes the plan's rule on the
    committed records of the length study: when a longer length completes, this reads it."""
    from experiments.study.report import Row
    from reliable_depth.sweep import load_sweep_config

    recipe = load_sweep_config(ROOT / "configs" / "recommended.yaml")
    (variant,), (tau,), (lam,) = recipe.variants, recipe.taus, recipe.lambdas
    study = spec.load_answer(ROOT / "configs" / "study" / "length.yaml")
    arms = [v for part in study["stages"]["len-3000"]["parts"] for v in part["variants"] if isinstance(v, dict)]
    assert {"name": variant.name, "model": variant.model, "lambdas": [lam]} in arms  # the study ran this recipe
    rep = report.answer_report(study, ROOT / "docs" / "results" / "study_length")
    pairs = len(spec.folds(study, "len-3000")) * len(study["stages"]["len-3000"]["seeds"])
    rule = report.recommendation(rep, Row.low_error(variant.name, tau).label, pairs)
    assert rule["iters"] is not None and rule["passes"], rule


def test_show_reproduces_the_length_tables_of_docs_study_md():
    """`show`'s text for the committed len-3000 records (rows, contrasts, between frames, diagnostics, the code line,
    every goal verdict) stands in docs/study.md digit for digit; other lengths, as they come, are read apart."""
    doc = (ROOT / "docs" / "study.md").read_text()
    rep = report.answer_report(spec.load_answer(ROOT / "configs" / "study" / "length.yaml"),
                               ROOT / "docs" / "results" / "study_length")  # fmt: skip
    ((name, entry),) = [(n, e) for n, e in rep.items() if e["iters"] == 3000 and e["method"] == "splatfacto-masked"]
    text = report.entry_text(name, entry)
    blocks = [b for b in text.split("\n\n") if b.startswith("|")]
    lines = [line for line in text.splitlines() if line.startswith(("code (", "goal ("))]
    assert len(blocks) >= 5 and sum(line.startswith("goal (") for line in lines) == 4  # the 4 masked rows
    for part in blocks + lines:
        assert part in doc, part.splitlines()[0]
