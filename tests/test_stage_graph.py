"""The content-addressed stage graph (issue 21): each input kind edited in turn reruns exactly the stages that read
it, and really rebuilds them; a resumed training stays evaluable; a moved run folder resumes; one process per
output folder. One tiny pipeline (12 iterations) is built once and copied, scene and run, into each test."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliable_depth.protocol.config import PipelineConfig, SupervisionConfig, TrainConfig
from reliable_depth.protocol.run import run_pipeline

BIN = Path(sys.executable).parent
STAGES = (
    "prior",
    "align",
    "train_rgb",
    "eval_rgb",
    "result_rgb",
    "render_train",
    "render_test",
    "mask",
    "validate",
    "train_masked",
    "eval_masked",
    "result_masked",
)


def settings(scene, out, iters=12, save_every=4):
    # 12 iterations draw each of the 12 training views once: an edit of a view no step draws leaves the model the
    # same bytes (checkpoints are addressed by their content), and its readers rightly skipped.
    return PipelineConfig(
        data=scene,
        output=out,
        train=TrainConfig(iters=iters, save_every=save_every, device="cpu", random_points=3000),
        supervision=SupervisionConfig(lam=0.1),
    )


def rerun(scene, out):
    """Run the pipeline again; the set of stages that ran (not skipped)."""
    logs = []
    run_pipeline(settings(scene, out), log=logs.append)
    return {line[7:].split(" ")[0] for line in logs if line.startswith("[run ] ")}, logs


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def finished(scene, tmp_path_factory):
    """(scene, run) of one finished tiny pipeline, never modified (tests work on copies)."""
    root = tmp_path_factory.mktemp("graph")
    work = root / "scene"
    shutil.copytree(scene, work)
    run_pipeline(settings(work, root / "run"), log=lambda *_: None)
    return work, root / "run"


@pytest.fixture
def copy(finished, tmp_path):
    """A copy of the finished scene and run (both moved: the run's records and config.yml must follow)."""
    scene, run = finished
    shutil.copytree(scene, tmp_path / "scene")
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "scene", tmp_path / "run"


def manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())["stages"]


def aligned_dir(scene: Path, run: Path) -> Path:
    return scene / manifest(run / "rgb")["align"]["outputs"]["depth_dir"]


def train_stem(scene: Path) -> str:
    return Path(json.loads((scene / "transforms.json").read_text())["train_filenames"][1]).stem


def final_checkpoint(run: Path, model: str) -> Path:
    return sorted((run / model / "model" / "splatfacto-masked" / "run" / "nerfstudio_models").glob("step-*"))[-1]


def test_mask_json_records_its_stage_key_and_the_hash_of_each_png(finished):
    """mask.json, written once by build_mask, carries what jobs sharing the mask folder compare: the mask stage's key
    and the content hash of every mask PNG."""
    scene, run = finished
    stage = manifest(run)["mask"]
    folder = scene / "masks" / stage["outputs"]["name"]
    meta = json.loads((folder / "mask.json").read_text())
    pngs = sorted(folder.glob("*.png"))
    assert meta["key"] == stage["key"] and len(pngs) == len(stage["files"]) > 0
    assert meta["files"] == {p.name: sha(p) for p in pngs}


def test_a_moved_run_folder_resumes_without_rerunning(copy, tmp_path):
    """Issue 21, defect 9 (failed on main: every stage reran "outputs changed", then looked under the old path)."""
    scene, run = copy  # the copy is the finished scene and run, moved together: nothing reruns
    ran, logs = rerun(scene, run)
    assert ran == set(), "\n".join(logs)
    moved = tmp_path / "elsewhere" / "run"  # the run alone: only result.json's path to the scene is rewritten
    shutil.move(run, moved)
    ran, logs = rerun(scene, moved)
    assert ran == {"result_rgb", "result_masked"}, "\n".join(logs)
    assert json.loads((moved / "rgb" / "result.json").read_text())["scene_path"] == os.path.relpath(
        scene, moved / "rgb"
    )
    from reliable_depth.checkpoints import load_pipeline, read_run_config

    config_path = moved / "masked" / "model" / "splatfacto-masked" / "run" / "config.yml"
    config = read_run_config(config_path)
    assert Path(config.get_base_dir()).resolve() == config_path.parent.resolve()
    _, _, checkpoint, _ = load_pipeline(config_path)
    assert checkpoint.resolve().is_relative_to(moved.resolve())


def _edit_image(scene: Path, run: Path) -> Path:
    path = scene / "images" / f"{train_stem(scene)}.png"
    image = cv2.imread(str(path))
    cv2.imwrite(str(path), 255 - image)
    return path


def _edit_lidar(scene: Path, run: Path) -> Path:
    path = scene / "lidar_depth" / f"{train_stem(scene)}.npy"
    np.save(path, np.load(path) * 1.5)
    return path


def _edit_raw_prior(scene: Path, run: Path) -> Path:
    path = scene / "priors" / "pydnet" / f"{train_stem(scene)}.npy"
    np.save(path, np.load(path) * 3.0)
    return path


def _edit_aligned(scene: Path, run: Path) -> Path:
    path = aligned_dir(scene, run) / f"{train_stem(scene)}.npy"
    np.save(path, np.load(path) * 0.5)
    return path


def _edit_mask(scene: Path, run: Path) -> Path:
    path = scene / "masks" / manifest(run)["mask"]["outputs"]["name"] / f"{train_stem(scene)}.png"
    cv2.imwrite(str(path), np.zeros_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    return path


def _edit_checkpoint(scene: Path, run: Path) -> Path:
    """The supervised model's final checkpoint replaced by its earlier (valid, different) one."""
    final = final_checkpoint(run, "masked")
    earlier = sorted(final.parent.glob("step-*"))[0]
    assert earlier != final
    shutil.copy(earlier, final)
    return final


def _edit_result(scene: Path, run: Path) -> Path:
    path = run / "masked" / "result.json"
    record = json.loads(path.read_text())
    record["metrics"]["psnr"] = 99.0
    path.write_text(json.dumps(record))
    return path


# What an edit reruns: a real input (image, LiDAR) changes what its readers compute; a derived file (raw or aligned
# prior, mask, checkpoint, result.json) is rebuilt by its own stage into what it was, and nothing downstream reruns.
EDITS = {
    "image": (_edit_image, set(STAGES), False),  # defect 2
    "lidar": (_edit_lidar, {"align", "train_masked", "eval_masked", "result_masked"}, False),
    "raw_prior": (_edit_raw_prior, {"prior"}, True),  # defect 5
    "aligned_prior": (_edit_aligned, {"align"}, True),
    "mask": (_edit_mask, {"mask"}, True),  # defect 3
    "checkpoint": (_edit_checkpoint, {"train_masked"}, True),  # defect 6
    "result": (_edit_result, {"result_masked"}, True),  # defect 7
}


def pristine(path: Path, copy_root: Path, finished) -> Path:
    """The file of the finished (never edited) scene or run that `path` of a copy was copied from."""
    return finished[0].parent / Path(path).relative_to(copy_root)


@pytest.mark.parametrize("kind", list(EDITS))
def test_each_input_kind_reruns_exactly_its_readers(finished, copy, kind):
    """Issue 21, defects 2, 3, 5, 6, 7 (each failed on main: an edited image "retrained" in seconds on the old
    checkpoints; a zeroed mask, an overwritten raw prior map, a replaced checkpoint and an edited result.json stayed
    as edited)."""
    scene, run = copy
    edit, expected, derived = EDITS[kind]
    rgb_before, masked_before = sha(final_checkpoint(run, "rgb")), sha(final_checkpoint(run, "masked"))
    path = edit(scene, run)
    edited, original = sha(path), sha(pristine(path, scene.parent, finished))
    assert edited != original
    ran, logs = rerun(scene, run)
    if kind == "checkpoint":  # retrained from the step before (bit-equal since issue 32: then nothing downstream)
        assert sha(path) != edited
        expected = expected | ({"eval_masked", "result_masked"} if sha(path) != original else set())
    else:  # a derived file is really rebuilt into what its stage makes of unchanged inputs; an input's edit stays
        assert sha(path) == (original if derived else edited)
    assert ran == expected, "\n".join(logs)
    rgb_after, masked_after = sha(final_checkpoint(run, "rgb")), sha(final_checkpoint(run, "masked"))
    assert (rgb_after != rgb_before) == ("train_rgb" in expected)  # a retrained model, not the old checkpoints
    assert (masked_after != masked_before) == ("eval_masked" in expected)  # evaluated again iff it changed
    # The recorded evaluation is the evaluation of the checkpoint that is there now, and result.json reports it.
    evaluation = json.loads((run / "masked" / "eval.json").read_text())
    assert evaluation["checkpoint_sha256"] == masked_after
    result = json.loads((run / "masked" / "result.json").read_text())
    assert result["metrics"] == evaluation["results"]
    ran, logs = rerun(scene, run)
    assert ran == set(), "\n".join(logs)


def test_a_realignment_is_what_the_supervised_model_trained_on(finished, copy):
    """Issue 21, defect 4 (failed on main: a raw map overwritten, then its aligned map: the alignment rebuilt that
    frame from the overwritten map, and the supervised model, trained on the old frame, was kept)."""
    scene, run = copy
    raw, aligned = _edit_raw_prior(scene, run), _edit_aligned(scene, run)
    rerun(scene, run)
    assert sha(raw) == sha(pristine(raw, scene.parent, finished))
    assert sha(aligned) == sha(pristine(aligned, scene.parent, finished))
    assert manifest(run)["train_masked"]["reads"][f"depth:{aligned.name}"] == sha(aligned)


def test_a_resumed_training_stays_evaluable(scene, tmp_path):
    """Issue 21, defect 1 (failed on main: killed after the RGB-only model's first checkpoint and rerun, the resumed
    training's config.yml kept load_step of a checkpoint the rotation deleted: eval_rgb, every rerun, ns-eval and
    ns-viewer failed with "checkpoint not found"). ns-eval and ns-viewer load the resumed run's last checkpoint."""
    out = tmp_path / "run"
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", RELIABLE_DEPTH_KILL_AT="after:4")
    cmd = [str(BIN / "reliable-depth"), "pipeline", "--data", str(scene), "--output", str(out)]
    cmd += ["--train.iters", "12", "--train.save-every", "4", "--train.device", "cpu", "--supervision.lam", "0.1"]
    cmd += ["--train.random-points", "3000"]
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == -9
    for _ in range(2):  # a rerun, and a rerun of that
        env.pop("RELIABLE_DEPTH_KILL_AT", None)
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rgb_only"]["psnr"] > 5 and summary["masked"]["psnr"] > 5
    config = out / "rgb" / "model" / "splatfacto-masked" / "run" / "config.yml"
    assert "load_step: null" in config.read_text()
    proc = subprocess.run(
        [str(BIN / "ns-eval"), "--load-config", str(config), "--output-path", str(tmp_path / "ns_eval.json")],
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "ns_eval.json").read_text())["checkpoint"].endswith("step-000000011.ckpt")
    # ns-viewer: nerfstudio's RunViewer.main as is (eval_setup, the viewer server, init_scene, update_scene), stopped
    # where it would serve forever
    proc = subprocess.run([sys.executable, "-c", VIEWER_PROBE, str(config)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "viewer step 11, serving" in proc.stdout


VIEWER_PROBE = """
import sys
from pathlib import Path

import nerfstudio.scripts.viewer.run_viewer as rv


class Serving(Exception):
    pass


class NoSleep:
    @staticmethod
    def sleep(_):
        raise Serving


start, seen = rv._start_viewer, []


def record_step(config, pipeline, step):
    seen.append(step)
    return start(config, pipeline, step)


rv._start_viewer, rv.time = record_step, NoSleep
try:
    rv.RunViewer(load_config=Path(sys.argv[1])).main()
except Serving:
    print(f"viewer step {seen[0]}, serving", flush=True)
    sys.exit(0)
sys.exit(1)
"""


def test_a_second_process_on_an_output_folder_stops_naming_the_holder(copy):
    """Issue 21, defect 8 (failed on main: two pipelines on one --output ran at once; one crashed with a misleading
    "render of view ... not found")."""
    from reliable_depth.protocol.graph import locked

    scene, run = copy
    cmd = [str(BIN / "reliable-depth"), "pipeline", "--data", str(scene), "--output", str(run)]
    cmd += ["--train.iters", "6", "--train.save-every", "4", "--train.device", "cpu", "--supervision.lam", "0.1"]
    cmd += ["--train.random-points", "3000"]
    with locked(run):  # this process is the first pipeline
        proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, TORCHDYNAMO_DISABLE="1"))
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and lines[0].startswith(f"error: {run.resolve()}: in use by pid {os.getpid()} on ")
    assert "Traceback" not in proc.stderr and "[run ]" not in proc.stdout


def test_the_code_identity_changes_with_any_source_file_and_nothing_else(tmp_path):
    """A result names the code that made it (timing.json, result.json): the digest of the package's Python and C++
    sources, unchanged by a copy or by files that are not source, changed by an edit to any source file."""
    import reliable_depth
    from reliable_depth.io import code_identity

    src = Path(reliable_depth.__file__).parent
    copy = tmp_path / "pkg"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))
    first = code_identity(copy)
    assert first == code_identity(src) and first["version"] == reliable_depth.__version__
    (copy / "notes.txt").write_text("not source")
    (copy / "__pycache__").mkdir(exist_ok=True)
    (copy / "__pycache__" / "x.py").write_text("cache")
    assert code_identity(copy) == first
    kernel = copy / "_raster_kernels" / "composite.cpp"
    kernel.write_text(kernel.read_text() + "\n// edited\n")
    assert code_identity(copy)["source"] != first["source"]
