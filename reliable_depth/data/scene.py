"""A scene folder and every path in it, in one place: what prepare-kitti / ns-process-data wrote, what the stages add.

    SCENE/transforms.json, images/          nerfstudio scene (any dataparser-readable layout)
    SCENE/lidar_depth/<stem>.npy            dense-ish ground truth for metrics and validation (KITTI); optional
    SCENE/colmap_depth/<stem>.npy           sparse anchors from a COLMAP model (colmap-anchors); optional
    SCENE/priors/<name>/                    raw monocular maps (prior stage)
    SCENE/depth_prior/                      aligned prior written by `reliable-depth align` (the default for ns-train)
    SCENE/aligned/<key>/                    aligned priors of pipeline/sweep runs, one folder per alignment key
    SCENE/masks/<name>/                     reliability mask sets (build-mask, pipeline)
    SCENE/renders/<key>/                    renders of a trained model (shared by its masks), keyed by the
                                            checkpoint's content

These folder names are declared here once; the stage modules import them.

Splits come from nerfstudio's own dataparser, so they are what training sees whatever layout the scene uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

from reliable_depth.io import DataError

LIDAR_DIR = "lidar_depth"
COLMAP_ANCHORS_DIR = "colmap_depth"
PRIORS_DIR = "priors"
DEFAULT_ALIGNED_DIR = "depth_prior"
ALIGNED_ROOT = "aligned"
MASKS_DIR = "masks"
RENDERS_DIR = "renders"
CLIPPED_DIR = "clipped"
"""Inside an aligned-prior folder: <stem>.png, 255 where the aligned prior was clipped at max_depth."""


def check_frames(transforms: Path, meta) -> None:
    """transforms.json's frames: a list of objects, each with a file_path, none listed twice (DataError naming the
    file and the frame otherwise: nerfstudio would raise a KeyError, or train twice on one image)."""
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{transforms}: expected a non-empty list 'frames'")
    seen: Dict[str, int] = {}
    for i, frame in enumerate(frames):
        path = frame.get("file_path") if isinstance(frame, dict) else None
        if not isinstance(path, str) or not path:
            raise DataError(f"{transforms}: frames[{i}] has no file_path")
        if path in seen:
            raise DataError(f"{transforms}: frames[{i}] lists {path} again (as frames[{seen[path]}])")
        seen[path] = i


@dataclass(frozen=True)
class Scene:
    """One scene folder; every stage asks it for paths instead of spelling them."""

    root: Path

    @staticmethod
    def at(path: Path) -> "Scene":
        root = Path(path)
        root = root.parent if root.suffix == ".json" else root
        if not (root / "transforms.json").exists():
            raise DataError(f"{root}: not a scene (no transforms.json); run prepare-kitti or ns-process-data first")
        from reliable_depth.io import read_json

        check_frames(root / "transforms.json", read_json(root / "transforms.json"))
        return Scene(root.resolve())

    @property
    def transforms(self) -> Path:
        return self.root / "transforms.json"

    def prior_dir(self, name: str) -> Path:
        return self.root / PRIORS_DIR / name

    def aligned_dir_name(self, key: str) -> str:
        """Folder name (relative to the scene, what the dataparser's --depth-dir takes) of an alignment key."""
        return f"{ALIGNED_ROOT}/{key}"

    def mask_dir(self, name: str) -> Path:
        return self.root / MASKS_DIR / name

    def anchors_dir(self, name: str) -> Path:
        return self.root / name

    @property
    def lidar_dir(self) -> Path:
        return self.root / LIDAR_DIR

    def ground_truth_dir(self) -> Optional[Path]:
        """Dense ground-truth depth (KITTI LiDAR) if the scene has it for every image, else None."""
        d = self.lidar_dir
        if not d.is_dir():
            return None
        stems = [s for split in ("train", "test") for s in self.stems(split)]
        return d if all((d / f"{s}.npy").exists() for s in stems) else None

    def stems(self, split: str) -> List[str]:
        """Image stems of a split as nerfstudio's dataparser reads them (train, val or test)."""
        return [p.stem for p in self.images(split)]

    def images(self, split: str) -> List[Path]:
        """Image files of a split as nerfstudio's dataparser reads them (train, val or test)."""
        cache = self.__dict__.get("_split_cache")
        if cache is None:
            cache = {split: self._dataparser_filenames(split) for split in ("train", "val", "test")}
            object.__setattr__(self, "_split_cache", cache)
        return list(cache[split])

    def _dataparser_filenames(self, split: str) -> List[Path]:
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

        parser = NerfstudioDataParserConfig(data=self.root, load_3D_points=False).setup()
        return [Path(f) for f in parser.get_dataparser_outputs(split=split).image_filenames]

    def all_images(self) -> List[Path]:
        """Every image of the scene (train and test; val is test in nerfstudio's split)."""
        return list(dict.fromkeys(self.images("train") + self.images("test")))

    def per_view(self, folder: Path, split: str, suffix: str = ".npy") -> List[Path]:
        """FOLDER/<stem><suffix> of each view of a split (depth maps, masks, anchors)."""
        return [Path(folder) / f"{s}{suffix}" for s in self.stems(split)]

    def seed_points(self) -> List[Path]:
        """The seed-point files a training of init lidar reads (transforms.json's ply_file_path, or a COLMAP model's
        points3D), for its key."""
        import json

        meta = json.loads(self.transforms.read_text())
        if "ply_file_path" in meta:
            return [self.root / meta["ply_file_path"]]
        model = self.root / "colmap" / "sparse" / "0"
        return [p for p in (model / "points3D.bin", model / "points3D.txt") if p.exists()][:1]

    def renders_dir(self, key: str) -> Path:
        return self.root / RENDERS_DIR / key
