"""Folds of views (`--test-offset`) and the second test set of skipped frames (`--between`), on the bundled frames."""

from __future__ import annotations

from pathlib import Path

import pytest

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
from reliable_depth.data.kitti import SplitSpec, prepare_kitti, split_frames
from reliable_depth.io import DataError, read_json

N_RAW = 30  # the bundled fragment


def test_every_kept_frame_is_a_test_frame_of_exactly_one_fold():
    kept = set(range(0, N_RAW, 2))
    tests = [split_frames(N_RAW, SplitSpec(subsample=2, test_every=5, test_offset=k))[1] for k in range(5)]
    counted = [f for fold in tests for f in fold]
    assert sorted(counted) == sorted(kept)  # each kept frame once: the folds partition the kept frames
    for k, fold in enumerate(tests):
        train, test = split_frames(N_RAW, SplitSpec(subsample=2, test_every=5, test_offset=k))
        assert not set(train) & set(test) and set(train) | set(test) == kept
        assert test == [2 * p for p in range(k, 15, 5)]


def test_default_offset_is_the_one_based_rule():
    spec = SplitSpec(subsample=2, test_every=5)
    assert split_frames(N_RAW, spec) == split_frames(N_RAW, SplitSpec(subsample=2, test_every=5, test_offset=4))
    assert "test_offset" not in spec.record() and "between" not in spec.record()  # old scenes keep their bytes


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"test_every": 5, "test_offset": 5}, "--test-offset 5 must be below --test-every 5"),
        ({"test_every": 5, "test_offset": -1}, "--test-offset must be an integer >= 0"),
        ({"test_every": 5, "test_offset": 1.5}, "--test-offset must be an integer >= 0"),
    ],
)
def test_bad_offsets_are_named(kwargs, message):
    with pytest.raises(DataError, match=message):
        SplitSpec(subsample=2, **kwargs)


def test_between_needs_skipped_frames(tmp_path):
    with pytest.raises(DataError, match="--between: --subsample 1 skips no frame"):
        prepare_kitti(
            BUNDLED_ROOT, BUNDLED_SEQUENCE, tmp_path / "s", SplitSpec(subsample=1, test_every=5, between=True)
        )
    assert not (tmp_path / "s").exists()  # checked before anything is written


def _prepare(out: Path, **split) -> dict:
    spec = SplitSpec(subsample=2, test_every=5, **split)
    return prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, out, spec, downscale=4, max_points=500)


def _split_images(scene: Path, split: str, eval_filenames: str = "test") -> list:
    config = ReliableDepthDataParserConfig(data=scene, eval_filenames=eval_filenames, depth_dir=None)
    outputs = config.setup().get_dataparser_outputs(split=split)
    return [Path(f).name for f in outputs.image_filenames]


def test_between_is_a_second_test_set_no_fold_trains_on(tmp_path):
    plain = _prepare(tmp_path / "plain")
    folds = [_prepare(tmp_path / f"fold{k}", test_offset=k, between=True) for k in (0, 4)]
    between = [f"{i:06d}.png" for i in range(1, N_RAW, 2)]
    for k, meta in zip((0, 4), folds):
        scene = tmp_path / f"fold{k}"
        assert [Path(f).name for f in meta["between_filenames"]] == between
        assert len(meta["frames"]) == N_RAW and (scene / "lidar_depth" / "000001.npy").exists()
        train, test = _split_images(scene, "train"), _split_images(scene, "test")
        assert not set(train) & set(between) and not set(test) & set(between)
        assert _split_images(scene, "test", "between") == between
        # The skipped frames' LiDAR never seeds a model: the seed points equal those of a scene without them.
        assert (scene / "points3D.ply").read_bytes() == (tmp_path / "plain" / "points3D.ply").read_bytes()
    assert folds[1]["test_filenames"] == plain["test_filenames"]  # offset 4 = the default split
    assert folds[0]["test_filenames"] != plain["test_filenames"]
    assert read_json(tmp_path / "fold0" / "transforms.json")["reliable_depth"]["split"]["test_offset"] == 0


def test_between_eval_without_the_list_is_named(tmp_path):
    _prepare(tmp_path / "plain")
    with pytest.raises(DataError, match="no between_filenames"):
        _split_images(tmp_path / "plain", "test", "between")
