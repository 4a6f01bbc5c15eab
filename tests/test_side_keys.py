"""The side keys are the graph's: a mask folder is found built through the mask stage's graph record (in the folder's
own manifest.json), not through mask.json's key; whose a training folder is comes from the training stage's record
before train_key.json; which prior maps are made again comes from the prior stage's record of the image hashes, not
from prior.json's per-image sha1.

One finished tiny pipeline (module fixture) is copied with its scene for each test that edits it (as in
tests/test_graph_caches.py).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tiny_pipeline
from tiny_pipeline import METHOD, ran, rerun

from reliable_depth.data.scene import Scene
from reliable_depth.io import file_hash, sha1_file, write_json
from reliable_depth.protocol.config import PriorConfig
from reliable_depth.protocol.graph import Records, digest
from reliable_depth.protocol.stages import At, prior_stage


@pytest.fixture(scope="module")
def finished(scene, tmp_path_factory) -> Path:
    return tiny_pipeline.finished(scene, tmp_path_factory.mktemp("finished"))


@pytest.fixture()
def copy(finished, tmp_path) -> Path:
    shutil.copytree(finished, tmp_path / "copy", symlinks=True)
    return tmp_path / "copy"


def manifest_path(root: Path, part: str = "") -> Path:
    return root / "run" / part / "manifest.json"


def stages(root: Path, part: str = "") -> dict:
    return json.loads(manifest_path(root, part).read_text())["stages"]


def forget(root: Path, stage: str) -> None:
    """Drop one stage's record from the run's manifest: the run meets that stage's shared outputs for the first time
    (a sweep job whose mask the baseline built)."""
    data = json.loads(manifest_path(root).read_text())
    del data["stages"][stage]
    write_json(manifest_path(root), data)


def mask_folder(root: Path) -> Path:
    return root / "scene" / "masks" / stages(root)["mask"]["outputs"]["name"]


def masked_model(root: Path) -> Path:
    return root / "run" / "masked" / "model"


def final_masked_checkpoint(root: Path) -> Path:
    return masked_model(root) / METHOD / "run" / "nerfstudio_models" / "step-000000011.ckpt"


def test_the_mask_folder_holds_the_mask_stage_record(finished):
    """The mask folder's manifest.json is the mask stage's graph record: the run's key, files and digest."""
    record = Records(mask_folder(finished)).get("mask")
    own = stages(finished)["mask"]
    assert record is not None
    assert (record["key"], record["files"], record["digest"]) == (own["key"], own["files"], own["digest"])


def test_a_mask_json_made_to_match_an_edited_mask_is_not_trusted_over_the_graph(copy):
    """A mask PNG overwritten and mask.json's hash of it changed to match (its key kept): a run meeting the mask
    folder for the first time builds the mask again (the folder's graph record has the mask's real hash), so the
    supervised model trains on the real mask and stays skipped. (Old code: mask.json's key and hashes were trusted,
    the edited mask was taken as built and the supervised model retrained on it.)"""
    folder = mask_folder(copy)
    png = sorted(folder.glob("*.png"))[0]
    original = png.read_bytes()
    cv2.imwrite(str(png), np.zeros(cv2.imread(str(png), cv2.IMREAD_UNCHANGED).shape, np.uint8))
    meta = json.loads((folder / "mask.json").read_text())
    meta["files"][png.name] = file_hash(png)
    write_json(folder / "mask.json", meta)
    forget(copy, "mask")
    text = rerun(copy)
    assert "[run ] mask (first run)" in text
    assert png.read_bytes() == original
    assert "[skip] train_masked" in text and "[skip] validate" in text


def test_a_mask_json_with_a_stale_key_does_not_hide_a_current_mask(copy):
    """mask.json's key edited: the mask folder's graph record still says it is this key's, unchanged, so a run meeting
    it for the first time takes it as built (nothing rendered, mask.json not rewritten) and nothing downstream runs.
    (Old code: mask.json's key decided; the mask was built again.)"""
    folder = mask_folder(copy)
    meta = json.loads((folder / "mask.json").read_text())
    write_json(folder / "mask.json", {**meta, "key": "0" * 64})
    before = (folder / "mask.json").read_bytes()
    forget(copy, "mask")
    text = rerun(copy)
    assert ran(text) == ["mask"] and "built by another run" in text
    assert (folder / "mask.json").read_bytes() == before


def test_a_mask_folder_of_an_older_run_gets_its_record_on_the_next_run(copy):
    """A mask folder without its manifest.json (made before the graph kept one there): the run, whose own record of
    the mask is current, skips every stage and writes the folder's record (so sweep jobs can take it)."""
    folder = mask_folder(copy)
    (folder / "manifest.json").unlink()
    (folder / ".hash_cache.json").unlink(missing_ok=True)
    assert ran(rerun(copy)) == []
    assert Records(folder).get("mask")["key"] == stages(copy)["mask"]["key"]


def test_a_deleted_or_edited_train_key_does_not_retrain_or_swap_a_finished_training(copy):
    """The supervised model's train_key.json deleted, then lambda changed: the folder is set aside under the key of the
    training the graph recorded in it (not as "unkeyed"), so changing lambda back takes it back instead of retraining.
    Its train_key.json then edited to name the other lambda's key: the graph's record says whose the folder is, so
    the other training is not passed off as this one: the right folder comes back. (Old code: the deleted key set the
    folder aside as model.stale-unkeyed and the way back retrained from scratch.)"""
    first = stages(copy)["train_masked"]["key"]
    first_sha = file_hash(final_masked_checkpoint(copy))
    (masked_model(copy) / "train_key.json").unlink()
    text = rerun(copy, lam=0.1)
    assert f"moved to model.stale-{first[:10]}" in text
    assert json.loads((copy / "run" / "masked" / f"model.stale-{first[:10]}" / "train_key.json").read_text()) == {
        "key": first
    }
    second = stages(copy)["train_masked"]["key"]
    second_sha = file_hash(final_masked_checkpoint(copy))
    assert second != first and second_sha != first_sha
    write_json(masked_model(copy) / "train_key.json", {"key": first})  # names the first training's key
    text = rerun(copy, lam=0.05)
    assert f"moved to model.stale-{second[:10]}" in text and "taken back" in text and "resuming" not in text
    assert file_hash(final_masked_checkpoint(copy)) == first_sha
    assert stages(copy)["train_masked"]["key"] == first


def test_a_half_finished_training_whose_train_key_was_edited_is_not_resumed_by_another_key(copy):
    """A half-finished supervised training (its final checkpoint gone, the graph's record of it not yet written) whose
    train_key.json was edited to name the key of another lambda: the key is not what the file's own basis (the
    settings, inputs and upstream it is the digest of, graph.key_basis) derives, so it is no claim; that lambda's
    training sets the folder aside and starts afresh instead of resuming checkpoints of other settings. (Old code:
    the key was taken as written and the other lambda resumed this training's step-8 checkpoint.)"""
    record = stages(copy)["train_masked"]
    basis = {"stage": "train_masked", **{k: record[k] for k in ("settings", "reads", "upstream")}}
    assert digest(basis) == record["key"]
    other = digest({**basis, "settings": {**basis["settings"], "lam": 0.1}})
    final_masked_checkpoint(copy).unlink()
    forget(copy, "train_masked")
    write_json(masked_model(copy) / "train_key.json", {"key": other, "basis": basis})
    text = rerun(copy, lam=0.1)
    assert "moved to model.stale-unkeyed" in text and "resuming" not in text
    assert stages(copy)["train_masked"]["key"] == other
    from reliable_depth.protocol.graph import checked_key  # (new with this check)

    claim = json.loads((masked_model(copy) / "train_key.json").read_text())
    assert checked_key(claim) == other and claim["basis"]["settings"]["lam"] == 0.1  # written with its basis


@pytest.fixture()
def scene_copy(scene, tmp_path) -> Path:
    out = tmp_path / "scene"
    shutil.copytree(scene, out, ignore=shutil.ignore_patterns("masks", "renders", "aligned", "depth_prior"))
    return out


def test_a_prior_json_with_a_wrong_image_sha1_does_not_hide_an_edited_image(scene_copy, tmp_path):
    """An image edited and prior.json's sha1 of it changed to match: the prior stage's record of the image hashes says
    the image changed, so its map (and only its map) is made again. (Old code: prior.json's per-image sha1 decided,
    the stale map was kept.)"""
    logs = []

    def prior():
        logs.clear()
        prior_stage(At(Scene.at(scene_copy), Records(tmp_path / "run"), logs.append), PriorConfig(), "cpu")

    prior()
    maps = scene_copy / "priors" / "pydnet"
    before = {p.name: p.read_bytes() for p in maps.glob("*.npy")}
    image = Scene.at(scene_copy).images("train")[0]
    cv2.imwrite(str(image), cv2.imread(str(image))[:, ::-1])  # mirrored
    record = json.loads((maps / "prior.json").read_text())
    record["inputs"][image.stem] = sha1_file(image)
    write_json(maps / "prior.json", record)
    prior()
    assert logs[0] == f"[run ] prior (inputs changed: scene:images/{image.name})"
    after = {p.name: p.read_bytes() for p in maps.glob("*.npy")}
    assert [n for n in before if after[n] != before[n]] == [f"{image.stem}.npy"]
