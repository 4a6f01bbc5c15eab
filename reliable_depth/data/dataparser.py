"""`reliable-depth-data`: nerfstudio's dataparser plus the per-image depth target, LiDAR ground truth and mask files.

Kept in its own module that imports only dataparser code: nerfstudio loads dataparser entry points while
`nerfstudio.configs.method_configs` is still being imported.

Both methods also train on any other nerfstudio dataparser (`nerfstudio-data`, `blender-data`, `colmap`, ...):
`ReliableDepthDataset` then reads nerfstudio's per-frame depth (`depth_filenames`) if there is any. This dataparser
adds what only this package's scene layout has: the depth prior folder, its clip masks, LiDAR ground truth,
reliability masks, a CPU-safe seed-point count and a non-interactive choice for COLMAP seed points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Type

import numpy as np
import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig
from nerfstudio.plugins.registry_dataparser import DataParserSpecification
from nerfstudio.utils.rich_utils import CONSOLE

from reliable_depth.data.scene import CLIPPED_DIR, DEFAULT_ALIGNED_DIR, LIDAR_DIR, MASKS_DIR, check_frames
from reliable_depth.io import DataError

"""Subfolder of the depth folder with one clip mask per prior, <stem>.png (255 = clipped at max_depth)."""
CPU_SEED_POINTS = 10_000
"""Seed-point cap of max_seed_points = -1 without CUDA: the torch rasterizer's cost per iteration grows steeply with
the Gaussian count (67k LiDAR seeds at 155x46: 70-84 s per iteration on a loaded 2-core CPU; 6k seeds: about 5 s)."""
SEED_POINTS_SEED = 0


def say(message: str) -> None:
    """One plain line on nerfstudio's console (no rich markup: paths and flags are printed as they are)."""
    CONSOLE.print(message, markup=False, highlight=False, soft_wrap=True)


@dataclass
class ReliableDepthDataParserConfig(NerfstudioDataParserConfig):
    """A nerfstudio scene (transforms.json) with a metric depth target and an optional reliability mask per image.

    Without a depth target (no `depth_dir` folder, and no per-frame `depth_file_path` in transforms.json) the scene
    still loads: RGB-only training (depth-lambda 0) needs no depth, and a model with depth-lambda > 0 refuses to
    start with an error that names this folder and the flag to set (`reliable_depth.data.dataset.
    check_depth_targets`).
    """

    _target: Type = field(default_factory=lambda: ReliableDepthDataParser)
    depth_dir: Optional[str] = DEFAULT_ALIGNED_DIR
    """Folder of the scene holding the depth target per image, <image stem>.npy, float32 z-depth in metres,
    0 = invalid. `reliable-depth align` writes depth_prior/ (with clip masks in depth_prior/clipped/); the LiDAR
    depth of `prepare-kitti` (lidar_depth/) works too. A missing folder means no depth target (per-frame
    depth_file_path of transforms.json is used if present); None ignores the folder."""
    gt_depth_dir: Optional[str] = LIDAR_DIR
    """Folder of ground-truth z-depth in metres (<stem>.npy, 0 = no return) for the depth metrics of test views.
    Skipped when the folder does not exist."""
    mask_name: Optional[str] = None
    """Reliability mask set to gate the depth loss: masks/<name>/<stem>.png (255 = reliable) of every training
    image. None means every pixel is reliable (global supervision, tau = 1)."""
    load_3D_points: bool = True
    """Seed Splatfacto from the scene's PLY (prepare-kitti writes LiDAR points there) or its COLMAP model."""
    max_seed_points: Optional[int] = -1
    """Most seed points kept (uniform subsample, fixed seed). -1 = auto: 10000 when no CUDA device is visible
    (the CPU rasterizer slows steeply with the count), no cap on a GPU; None or 0 = never cap; N > 0 = cap at N."""
    eval_filenames: Literal["test", "between"] = "test"
    """Which list of transforms.json the test split reads: test_filenames (the held-out views) or between_filenames
    (the frames `prepare-kitti --between` adds: skipped by the subsample, never trained on by any fold). ns-eval
    of a run with `between` evaluates the same model on that second test set."""
    colmap_points: Literal["create", "skip"] = "create"
    """When transforms.json has no ply_file_path but colmap/sparse/0 exists (and load_3D_points is on), stock
    nerfstudio asks on the terminal whether to convert the COLMAP points (EOFError without a terminal). 'create':
    seed from colmap/sparse/0/points3D.{bin,txt}, read in memory (the scene is not modified); 'skip': random
    initialisation."""


def resolve_seed_cap(setting: Optional[int]) -> Optional[int]:
    """The seed-point cap that `max_seed_points` means on this machine (None = no cap)."""
    if setting is None or setting == 0:
        return None
    if setting == -1:
        return None if torch.cuda.is_available() else CPU_SEED_POINTS
    if setting < 0:
        raise DataError(f"--max-seed-points {setting}: use -1 (auto), 0 (keep all) or a positive count")
    return int(setting)


def subsample_seed_points(metadata: Dict, cap: int) -> Optional[int]:
    """Keep `cap` of the seed points (uniformly at random, fixed seed, original order); returns the count before,
    or None when nothing was dropped."""
    xyz = metadata["points3D_xyz"]
    n = int(xyz.shape[0])
    if n <= cap:
        return None
    generator = torch.Generator().manual_seed(SEED_POINTS_SEED)
    keep = torch.randperm(n, generator=generator)[:cap].sort().values
    metadata["points3D_xyz"] = xyz[keep]
    metadata["points3D_rgb"] = metadata["points3D_rgb"][keep]
    return n


def read_colmap_points(model_dir: Path) -> tuple[np.ndarray, np.ndarray, Path]:
    """xyz (float32, COLMAP world frame) and rgb (uint8) of a COLMAP model's points3D.bin or points3D.txt."""
    from nerfstudio.data.utils.colmap_parsing_utils import read_points3D_binary, read_points3D_text

    if (model_dir / "points3D.bin").exists():
        path = model_dir / "points3D.bin"
        points = read_points3D_binary(str(path))
    elif (model_dir / "points3D.txt").exists():
        path = model_dir / "points3D.txt"
        points = read_points3D_text(str(path))
    else:
        raise DataError(f"{model_dir}: no points3D.bin or points3D.txt (pass --colmap-points skip for random seeds)")
    xyz = np.array([p.xyz for p in points.values()], np.float32).reshape(-1, 3)
    rgb = np.array([p.rgb for p in points.values()], np.uint8).reshape(-1, 3)
    return xyz, rgb, path


class ReliableDepthDataParser(Nerfstudio):
    """Adds `depth_target_filenames`, `depth_clipped_filenames`, `gt_depth_filenames`, `reliability_mask_filenames`,
    `depth_target_missing` and `dataparser_scale` to the metadata, matched to images by file stem."""

    config: ReliableDepthDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        scene = self.config.data if self.config.data.is_dir() else self.config.data.parent
        check_frames(scene / "transforms.json", self._load_meta(scene))
        from_colmap = self._colmap_points_instead_of_prompt(scene)
        if split == "test" and self.config.eval_filenames == "between":
            if "between_filenames" not in self._load_meta(scene):
                raise DataError(f"{scene / 'transforms.json'}: no between_filenames (prepare it with --between)")
            split = "between"  # nerfstudio's parser reads the list named {split}_filenames
        outputs = super()._generate_dataparser_outputs(split)
        if from_colmap:
            self._add_colmap_points(outputs)
        self._cap_seed_points(outputs.metadata)

        distortion = outputs.cameras.distortion_params
        if distortion is not None and torch.any(distortion != 0):
            raise DataError(
                f"{scene}: cameras have lens distortion; depth targets and masks are per-pixel, so undistort the "
                "images first (e.g. a COLMAP PINHOLE model)"
            )
        stems = [Path(f).stem for f in outputs.image_filenames]

        depth_files: Optional[List[Path]] = None
        clipped_files: Optional[List[Path]] = None
        missing: Optional[str] = None
        if self.config.depth_dir is None:
            missing = f"{scene}: --depth-dir is None"
        elif not (scene / self.config.depth_dir).is_dir():
            missing = (
                f"{scene / self.config.depth_dir}: depth target folder not found. Run `reliable-depth prior` and "
                f"`reliable-depth align` on {scene}, or pass --depth-dir lidar_depth to supervise with LiDAR"
            )
        else:
            depth_dir = scene / self.config.depth_dir
            depth_files = self._files_for(depth_dir, stems, ".npy", "depth target")
            if (depth_dir / CLIPPED_DIR).is_dir():
                clipped_files = self._files_for(depth_dir / CLIPPED_DIR, stems, ".png", "clip mask")

        gt_files = None
        if self.config.gt_depth_dir is not None and (scene / self.config.gt_depth_dir).is_dir():
            gt_files = self._files_for(scene / self.config.gt_depth_dir, stems, ".npy", "ground-truth depth")

        mask_files: Optional[List[Optional[Path]]] = None
        if self.config.mask_name is not None:
            mask_dir = scene / MASKS_DIR / self.config.mask_name
            if not mask_dir.is_dir():
                known = sorted(p.name for p in (scene / MASKS_DIR).glob("*") if p.is_dir())
                raise DataError(f"{mask_dir}: no mask set {self.config.mask_name!r} (mask sets: {known or 'none'})")
            all_stems = {Path(f["file_path"]).stem for f in self._load_meta(scene)["frames"]}
            strangers = sorted(p.name for p in mask_dir.glob("*.png") if p.stem not in all_stems)
            if strangers:
                raise DataError(f"{mask_dir}: masks for images that are not in the scene: {strangers[:5]}")
            if split == "train":
                mask_files = list(self._files_for(mask_dir, stems, ".png", "reliability mask"))
            else:  # masks are built from training views; test views keep every pixel (unused by any loss)
                mask_files = [p if p.exists() else None for p in (mask_dir / f"{s}.png" for s in stems)]

        outputs.metadata.update(
            {
                "depth_target_filenames": depth_files,
                "depth_clipped_filenames": clipped_files,
                "depth_target_missing": missing,
                "gt_depth_filenames": gt_files,
                "reliability_mask_filenames": mask_files,
                "dataparser_scale": float(outputs.dataparser_scale),
            }
        )
        return outputs

    def _colmap_points_instead_of_prompt(self, scene: Path) -> bool:
        """Decide nerfstudio's interactive COLMAP question from `colmap_points`; True when the points are to be read
        from the COLMAP model after the stock parser ran."""
        colmap_path = self.config.data / "colmap/sparse/0"  # where the stock parser looks
        if not self.config.load_3D_points or "ply_file_path" in self._load_meta(scene) or not colmap_path.exists():
            return False
        if self.config.colmap_points == "skip" and not getattr(self, "prompted_user", False):
            say(f"seed points: random (--colmap-points skip: {colmap_path} is not read)")
        self.prompted_user, self.create_pc = True, False  # the stock parser neither asks nor writes the scene
        return self.config.colmap_points == "create"

    def _add_colmap_points(self, outputs: DataparserOutputs) -> None:
        """The COLMAP points in dataparser coordinates: what stock nerfstudio's 'yes' (a PLY written into the scene
        with applied_transform, then the dataparser transform and scale) gives, without writing anything."""
        xyz, rgb, path = read_colmap_points(self.config.data / "colmap/sparse/0")
        if not getattr(self, "_told_colmap", False):
            self._told_colmap = True
            say(
                f"seed points: {len(xyz):,} from {path} (transforms.json has no ply_file_path; nothing is written; "
                "--colmap-points skip for random init)"
            )
        if len(xyz) == 0:
            return
        pts = torch.from_numpy(xyz)
        # dataparser_transform maps original (COLMAP) coordinates to dataparser coordinates: it includes
        # applied_transform, which the stock parser defaults to the COLMAP axis swap when transforms.json lacks it.
        pts = (
            torch.cat([pts, torch.ones_like(pts[:, :1])], -1)
            @ outputs.dataparser_transform.T
            * outputs.dataparser_scale
        )
        outputs.metadata.update({"points3D_xyz": pts, "points3D_rgb": torch.from_numpy(rgb)})

    def _cap_seed_points(self, metadata: Dict) -> None:
        if "points3D_xyz" not in metadata:
            return
        cap = resolve_seed_cap(self.config.max_seed_points)
        if cap is None:
            return
        before = subsample_seed_points(metadata, cap)
        if before is not None and not getattr(self, "_told_seed_cap", False):
            self._told_seed_cap = True
            why = "no CUDA device (CPU rasterizer)" if self.config.max_seed_points == -1 else "--max-seed-points"
            say(
                f"seed points: {before:,} -> {cap:,}, uniformly subsampled (seed {SEED_POINTS_SEED}; {why}); "
                "--max-seed-points 0 keeps all, --max-seed-points N keeps N"
            )

    def _load_3D_points(self, ply_file_path: Path, transform_matrix: torch.Tensor, scale_factor: float):
        """nerfstudio's seed-point loading, read with plyfile instead of open3d (no 900 MB dependency to read a PLY)."""
        from plyfile import PlyData

        vertex = PlyData.read(str(ply_file_path))["vertex"]
        if vertex.count == 0:
            return None
        xyz = torch.from_numpy(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1).astype(np.float32))
        xyz = torch.cat([xyz, torch.ones_like(xyz[..., :1])], -1) @ transform_matrix.T * scale_factor
        names = vertex.data.dtype.names
        if {"red", "green", "blue"} <= set(names):
            rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1).astype(np.uint8)
        else:
            rgb = np.full((vertex.count, 3), 128, np.uint8)
        return {"points3D_xyz": xyz, "points3D_rgb": torch.from_numpy(rgb)}

    @staticmethod
    def _files_for(folder: Path, stems: List[str], suffix: str, what: str) -> List[Path]:
        files = [folder / f"{s}{suffix}" for s in stems]
        missing = [p.name for p in files if not p.exists()]
        if missing:
            raise DataError(f"{folder}: no {what} for {len(missing)} image(s), e.g. {missing[:5]}")
        return files

    def _load_meta(self, scene: Path) -> dict:
        from nerfstudio.utils.io import load_from_json

        path = self.config.data if self.config.data.suffix == ".json" else scene / "transforms.json"
        return load_from_json(path)


reliable_depth_dataparser = DataParserSpecification(
    config=ReliableDepthDataParserConfig(),
    description="nerfstudio scene + metric depth prior and reliability masks (reliable-depth)",
)
