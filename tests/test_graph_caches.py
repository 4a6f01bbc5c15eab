"""The stage graph owns what its stages read: checkpoints addressed by their content (a retrain that reproduces its
model leaves its dependents alone; two runs of one setting share one mask and one render folder), renders as
recorded outputs, records that name the alignment an evaluation read, and a hash cache that sees every edit.

One finished tiny pipeline (module fixture) is copied with its scene for each test that edits it: a run folder moved
with its scene resumes with every stage skipped, so each copy starts from a finished run.
"""

from __future__ import annotations

import io
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import tiny_pipeline
import torch
from tiny_pipeline import METHOD, ran, rerun

from reliable_depth import io as rd_io
from reliable_depth.io import file_hash
from reliable_depth.protocol.graph import Records
from reliable_depth.protocol.training import evaluate
from reliable_depth.trainer import write_checkpoint


@pytest.fixture(scope="module")
def finished(scene, tmp_path_factory) -> Path:
    return tiny_pipeline.finished(scene, tmp_path_factory.mktemp("finished"))


@pytest.fixture()
def copy(finished, tmp_path) -> Path:
    shutil.copytree(finished, tmp_path / "copy", symlinks=True)
    return tmp_path / "copy"


def rgb_checkpoints(root: Path) -> Path:
    return root / "run" / "rgb" / "model" / METHOD / "run" / "nerfstudio_models"


def manifest(root: Path, part: str = "") -> dict:
    return json.loads((root / "run" / part / "manifest.json").read_text())["stages"]


def test_checkpoint_bytes_depend_only_on_their_content(tmp_path):
    """The same state saved under two names (through two temporary names) is one sha256; the zip entries are not
    named after any file (torch.save on a path names them `<file stem>/...`)."""
    state = {"step": 3, "pipeline": {"w": torch.arange(6.0).reshape(2, 3)}, "rng": torch.get_rng_state()}
    a, b = tmp_path / "a" / "step-000000003.ckpt", tmp_path / "b" / "other.ckpt"
    for path in (a, b):
        path.parent.mkdir()
        write_checkpoint(state, path, path.parent / ".tmp")
    assert a.read_bytes() == b.read_bytes()
    assert all(n.startswith("archive/") for n in zipfile.ZipFile(a).namelist())
    assert torch.equal(torch.load(a)["pipeline"]["w"], state["pipeline"]["w"])
    assert not list((tmp_path / "a" / ".tmp").iterdir())  # nothing left beside it


def test_a_retrain_that_reproduces_its_model_leaves_its_dependents_alone(copy):
    """The RGB-only model's final checkpoint deleted: it is retrained (resumed from step 8) to the same bytes, and no
    stage that reads the checkpoint (its evaluation, renders, mask, validation, the supervised model) runs again."""
    final = rgb_checkpoints(copy) / "step-000000011.ckpt"
    sha = file_hash(final)
    final.unlink()
    text = rerun(copy)
    assert "resuming" in text and "from step 8" in text
    assert ran(text) == ["train_rgb"]  # result.json keeps the speed of the training that made this model
    assert file_hash(final) == sha


def test_two_runs_of_one_setting_share_one_mask_and_one_render_folder(copy):
    text = rerun(copy, "second")
    assert "[run ] train_rgb" in text and "[run ] mask" in text  # a new run folder: everything is built again
    scene = copy / "scene"
    assert len(list((scene / "masks").iterdir())) == 1
    assert len(list((scene / "renders").iterdir())) == 1
    assert (
        manifest(copy, "rgb")["train_rgb"]["files"]
        == json.loads((copy / "second" / "rgb" / "manifest.json").read_text())["stages"]["train_rgb"]["files"]
    )


def test_a_damaged_render_is_rendered_again_not_cut_into_the_mask(copy):
    scene = copy / "scene"
    (renders,) = list((scene / "renders").iterdir())
    render = sorted((renders / "train").glob("*.npz"))[0]
    data = dict(np.load(render))
    data["error"][:] = 0  # every pixel "reliable"
    np.savez(render, **data)
    (mask_dir,) = list((scene / "masks").iterdir())
    mask = mask_dir / f"{render.stem}.png"
    original = mask.read_bytes()
    import cv2

    cv2.imwrite(str(mask), np.zeros(cv2.imread(str(mask), cv2.IMREAD_UNCHANGED).shape, np.uint8))
    text = rerun(copy)
    assert "[run ] render_train (outputs changed" in text and "[run ] mask (outputs changed" in text
    assert mask.read_bytes() == original
    assert "[skip] train_masked" in text


def test_an_evaluation_of_a_skipped_training_reads_the_current_alignment(copy):
    """A test image edited: a new alignment folder; the supervised model is rightly kept (its training views' maps
    are the same content) but its config.yml and its evaluation name the new folder; the superseded folder deleted,
    reruns and ns-eval's computation still work."""
    scene = copy / "scene"
    test_image = scene / json.loads((scene / "transforms.json").read_text())["test_filenames"][0]
    import cv2

    cv2.imwrite(str(test_image), cv2.imread(str(test_image))[:, ::-1])  # mirrored
    old_dir = manifest(copy, "rgb")["align"]["outputs"]["depth_dir"]
    text = rerun(copy)
    new_dir = manifest(copy, "rgb")["align"]["outputs"]["depth_dir"]
    assert new_dir != old_dir
    assert "[skip] train_masked" in text and "[run ] eval_masked" in text
    config = copy / "run" / "masked" / "model" / METHOD / "run" / "config.yml"
    assert f"depth_dir: {new_dir}" in config.read_text()
    shutil.rmtree(scene / old_dir)
    assert ran(rerun(copy)) == []
    assert evaluate(config, copy / "eval.json")["results"]["psnr"] > 0


def test_the_hash_cache_sees_an_edit_that_keeps_size_and_mtime(tmp_path, monkeypatch):
    """An in-place edit of a LiDAR-like file with its size and mtime put back (cp -p, rsync -a, tar x): the cache of
    a later process (read from .hash_cache.json) does not stand in for its hash."""
    monkeypatch.setattr(rd_io, "RACY_NS", 0, raising=False)  # hashes of just-written files are cached too
    folder = tmp_path / "run"
    folder.mkdir()
    f = tmp_path / "0000000002.npy"
    np.save(f, np.arange(100, dtype=np.float32))
    before = file_hash(f)
    Records(folder).put("align", {"key": "k", "files": {}, "outputs": {}, "digest": "d", "seconds": 0.0})
    st = f.stat()
    time.sleep(0.05)  # past the kernel's coarse timestamp tick
    edited = np.arange(100, dtype=np.float32)
    edited[7] = -1
    buf = io.BytesIO()
    np.save(buf, edited)
    with open(f, "r+b") as handle:  # in place: same inode, same size
        handle.write(buf.getvalue())
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert f.stat().st_size == st.st_size and f.stat().st_mtime_ns == st.st_mtime_ns
    rd_io.HASHES.clear()  # a new process: only the cache file
    Records(folder)
    assert file_hash(f) != before


def read_only_rerun(root: Path) -> subprocess.CompletedProcess:
    """The pipeline command on `root`'s run with its scene bind-mounted read-only (a private mount namespace)."""
    scene, run = root / "scene", root / "run"
    cmd = [str(Path(sys.executable).parent / "reliable-depth"), "pipeline", "--data", str(scene), "--output", str(run)]
    cmd += ["--train.iters", "12", "--train.save-every", "4", "--train.device", "cpu", "--train.random-points", "500"]
    cmd += ["--supervision.lam", "0.05"]
    script = f"mount --bind -o ro {shlex.quote(str(scene))} {shlex.quote(str(scene))} && exec {shlex.join(cmd)}"
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    return subprocess.run(["unshare", "-m", "sh", "-c", script], env=env, capture_output=True, text=True)


def test_a_read_only_scene_skips_a_finished_run_and_names_what_it_cannot_write(copy):
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        pytest.skip("no private mount namespace here (unshare -m) to mount the scene read-only")
    proc = read_only_rerun(copy)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    assert any(x.startswith("[skip] train_masked") for x in lines), proc.stdout[-2000:]
    assert not [x for x in lines if x.startswith("[run ]")], proc.stdout[-2000:]
    (mask_dir,) = list((copy / "scene" / "masks").iterdir())
    sorted(mask_dir.glob("*.png"))[0].unlink()  # now the mask stage must write into the scene
    proc = read_only_rerun(copy)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    (line,) = [x for x in proc.stderr.splitlines() if x.startswith("error:")]
    assert str(copy / "scene") in line and ("not writable" in line or "cannot write" in line)
