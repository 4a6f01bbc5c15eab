"""The scenes a study trains on: the prepared (or packed) scene at the study's resolution, its folds, and the
validation copy of each (2 training views held out as its test views; the true test views left out)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple

from reliable_depth.data.kitti import SplitSpec
from reliable_depth.io import DataError, read_json, write_json

HELD_OUT_POSITIONS = (2, 7)
"""0-based positions among the 12 training views held out as validation views (the 3rd and 8th: each between two
training views, one in each half of the drive)."""
SPARSE = dict(subsample=2, test_every=5)
"""The bundled fragment's sparse split: every 2nd raw frame kept (15), every 5th kept frame a test view."""


def _copy_scene(scene: Path, out: Path, split: Dict) -> Path:
    """A copy of `scene` with its transforms.json's split replaced by `split`.

    A copy, not links: the stages write their outputs into the scene (priors/, aligned/, masks/), and an output
    reached through a link into the other scene would be the other scene's file (the stage graph refuses it)."""
    meta = {**read_json(scene / "transforms.json"), **split}
    out.mkdir(parents=True, exist_ok=True)
    for entry in scene.iterdir():
        target = out / entry.name
        if target.is_symlink():  # made by an earlier version of validation_scene
            target.unlink()
        if entry.name == "transforms.json" or target.exists():
            continue
        if entry.is_dir():
            shutil.copytree(entry, target, symlinks=False)
        else:
            shutil.copy2(entry, target)
    write_json(out / "transforms.json", meta)
    return out


def validation_scene(scene: Path, out: Path) -> Path:
    """A copy of `scene` whose train split leaves out HELD_OUT_POSITIONS and whose test split is those views."""
    train = list(read_json(scene / "transforms.json")["train_filenames"])
    held = [train[i] for i in HELD_OUT_POSITIONS]
    split = {"train_filenames": [f for f in train if f not in held], "val_filenames": held, "test_filenames": held}
    return _copy_scene(scene, out, split)


def fold_scene(scene: Path, fold: int, out: Path) -> Path:
    """Fold `fold` of a prepared scene: of its sparse frames (train and test, in frame order) every `test_every`-th
    starting at `fold` is a test view, the rest train; `between_filenames` (prepared with --between) kept as they
    are. The same scene as `prepare-kitti --test-offset FOLD` (its transforms.json to the byte: the split recorded
    with its offset), made from the prepared one by a copy."""
    meta = read_json(scene / "transforms.json")
    record = meta.get("reliable_depth", {})
    try:  # the data package's split rule: the offset's range (check_split) and which kept frames are tests (is_test)
        spec = SplitSpec(**{**record.get("split", SPARSE), "test_offset": fold})
    except DataError as err:
        raise SystemExit(f"fold {fold}: {err}") from None
    frames = sorted(set(meta["train_filenames"]) | set(meta["test_filenames"]))  # the kept frames, in frame order
    test = [f for i, f in enumerate(frames) if spec.is_test(i)]
    split = {"train_filenames": [f for f in frames if f not in test], "val_filenames": test, "test_filenames": test}
    if "split" in record:
        # SplitSpec's own record: its field order (test_offset before between) is prepare-kitti's
        split["reliable_depth"] = {**record, "split": spec.record()}
    return _copy_scene(scene, out, split)


FoldHook = Callable[[Path, int, Path], Path]


class Scenes:
    """The scene of each (views, fold) of a run, made when first asked for: the base scene, its folds (through
    `fold_hook`: a function of (scene, fold, folder) that returns the fold's scene) and the validation copy of each
    (`val_name`: the base's, default BASE_val)."""

    def __init__(self, base: Path, work: Path, fold_hook: FoldHook = fold_scene, val_name: Optional[str] = None):
        self.base, self.work, self.fold_hook = Path(base), Path(work), fold_hook
        self.val_name = val_name or f"{self.base.name}_val"
        self._made: Dict[Tuple[str, Optional[int]], Path] = {}

    def of(self, views: str, fold: Optional[int] = None) -> Path:
        if ("test", fold) not in self._made:
            folder = self.work / f"{self.base.name}_fold{fold}"
            self._made["test", fold] = self.base if fold is None else self.fold_hook(self.base, fold, folder)
        test = self._made["test", fold]
        if views != "test" and (views, fold) not in self._made:
            name = self.val_name if fold is None else f"{test.name}_val"
            self._made[views, fold] = validation_scene(test, self.work / name)
        return self._made[views, fold]


def bundled_scene(out: Path, resolution: str, max_points: Optional[int] = None, between: bool = False) -> Path:
    """The bundled frames prepared here in the sparse split: 621x187 (half) or 310x93 (quarter); `between`: with the
    15 frames the subsample skips as a second test set (they also join the pose normalisation, so every fold made
    from this scene is normalised alike)."""
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import prepare_kitti

    if not (out / "transforms.json").exists():
        down = {"half": 1, "quarter": 2}[resolution]
        points = max_points or 60_000 // down**2
        split = SplitSpec(**SPARSE, between=between)
        prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, out, split, down, max_points=points)
    return out


def base_scene(args, study: Dict, work: Path) -> Tuple[Path, str]:
    """The study's scene and its resolution. The depth study: 310x93 prepared here (quarter), 621x187 (half) or the
    full frames from the pack. An answer-kind study: 621x187 from the pack where it holds the priors' maps (GPU
    machine), else prepared here from the bundled frames (the priors then run here); 310x93 with --smoke. A study
    with `between: true` always prepares its own (scene_RES_between: the pack has no in-between frames)."""
    from benchmarks.scenes import prepare_half_scene, unpack_scene

    packed = Path(args.packed)
    if study["kind"] == "depth":
        resolution = args.resolution or study.get("resolution", "full")
        if resolution == "quarter":
            return bundled_scene(work / "scene_quarter", "quarter", max_points=6000), resolution
        if resolution == "half":
            scene = work / "scene_half"
            return (scene if scene.exists() else prepare_half_scene(packed.parent, work)), resolution
        return (work / "scene" if (work / "scene").exists() else unpack_scene(packed, work)), resolution
    resolution = "quarter" if args.smoke else args.resolution or study.get("resolution", "half")
    if study.get("between"):
        return bundled_scene(work / f"scene_{resolution}_between", resolution, between=True), resolution
    scene = work / f"scene_{resolution}"
    if not (scene / "transforms.json").exists() and resolution == "half":
        if (packed.parent / "pydnet_raw_half.npz").exists():
            return prepare_half_scene(packed.parent, work), resolution
    return bundled_scene(scene, resolution), resolution
