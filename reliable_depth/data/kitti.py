"""KITTI odometry -> a nerfstudio scene with the paper's sparse split, projected LiDAR depth and LiDAR seed points.

Layout read (pykitti's): ROOT/sequences/SEQ/{image_2/*.png, velodyne/*.bin, calib.txt, times.txt} and
ROOT/poses/SEQ.txt (T_w_cam0 per frame, 3x4 row-major). Calibration and poses are parsed and checked here (pykitti's
own parsers turn a NaN, a garbage row or a singular matrix into a traceback or a silent NaN); images and scans are
read with pykitti's readers after each selected file has been checked. Layout written (SCENE):

    images/NNNNNN.png          camera-2 images (optionally downscaled)
    lidar_depth/NNNNNN.npy     float32 z-depth in metres in image_2, nearest return per pixel, 0 = no return
    points3D.ply               LiDAR points seen by the selected frames, world frame, coloured from image_2
    transforms.json            nerfstudio format, OpenGL camera-to-world, train/val/test file lists
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np
import tyro
from PIL import Image
from pykitti.utils import load_image, load_velo_scan
from tqdm import tqdm
from typing_extensions import Annotated

from reliable_depth.io import DataError, ensure_writable_dir, write_image, write_json, write_npy, write_ply_points
from reliable_depth.paper import MAX_DEPTH

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _check_int(flag: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise DataError(f"{flag} must be an integer >= {minimum}, got {value!r}")


def _check_number(flag: str, value, minimum: float, strict: bool) -> None:
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.number)) and np.isfinite(value)
    if not ok or (value <= minimum if strict else value < minimum):
        raise DataError(f"{flag} must be a finite number {'>' if strict else '>='} {minimum:g}, got {value!r}")


@dataclass
class SplitSpec:
    """Which raw frames are used and how they split (the paper's protocol)."""

    first: int = 0
    """First raw frame index."""
    num_frames: Optional[int] = None
    """Number of raw frames from `first` (all remaining frames if None)."""
    subsample: int = 2
    """Keep every `subsample`-th raw frame (2 = the paper's 2.5 Hz sparse setting)."""
    test_every: int = 10
    """Of the kept frames, every `test_every`-th (1-based: positions test_every-1, 2*test_every-1, ...) is a test
    frame, the rest train. 88 kept frames give 8 test frames, as in the paper's fragment 034."""
    test_offset: Optional[int] = None
    """0-based position among the kept frames of the first test frame; the test frames are then positions
    test_offset, test_offset + test_every, ... None = test_every - 1 (the 1-based rule above). Offsets 0 ..
    test_every - 1 are the folds of a cross-validation: each kept frame is a test frame of exactly one fold."""
    between: bool = False
    """Also write the raw frames of the selected range that `subsample` skips and list them as
    `between_filenames` in transforms.json: a second test set that no split of any fold trains on (evaluate with
    `reliable-depth-data --eval-filenames between`). They join the pose normalisation, so every fold of one fragment
    is normalised alike."""

    def __post_init__(self) -> None:
        check_split(self)

    def record(self) -> Dict:
        """The split as transforms.json records it (fields at their default left out, so scenes prepared before
        they existed keep their bytes)."""
        out = asdict(self)
        for key in ("test_offset", "between"):
            if out[key] == SplitSpec.__dataclass_fields__[key].default:
                del out[key]
        return out

    def is_test(self, position: int) -> bool:
        """Whether the kept frame at 0-based `position` is a test frame."""
        offset = self.test_every - 1 if self.test_offset is None else self.test_offset
        return position % self.test_every == offset


def check_split(spec: SplitSpec) -> None:
    """DataError naming the flag when a split field is out of range (tyro and the sweep loader report it)."""
    _check_int("--first", spec.first, 0)
    if spec.num_frames is not None:
        _check_int("--num-frames", spec.num_frames, 1)
    _check_int("--subsample", spec.subsample, 1)
    _check_int("--test-every", spec.test_every, 2)
    if spec.test_offset is not None:
        _check_int("--test-offset", spec.test_offset, 0)
        if spec.test_offset >= spec.test_every:
            raise DataError(f"--test-offset {spec.test_offset} must be below --test-every {spec.test_every}")
    if not isinstance(spec.between, bool):
        raise DataError(f"--between must be true or false, got {spec.between!r}")


@dataclass(kw_only=True)
class KittiFragment(SplitSpec):
    """A KITTI odometry fragment and how it becomes a scene: prepare-kitti's arguments and a sweep's scenes[].kitti."""

    root: Annotated[Path, tyro.conf.arg(aliases=("--kitti-root",))]
    """KITTI odometry root holding sequences/SEQ/ and poses/SEQ.txt."""
    sequence: str
    """Sequence name, e.g. 02."""
    downscale: int = 1
    """Integer image downscale (intrinsics and LiDAR depth follow)."""
    voxel_size: float = 0.1
    """Voxel size in metres for the accumulated LiDAR seed points (0: no voxel merge)."""
    max_points: int = 300_000
    """Random subset of at most this many seed points."""
    far_points_per_frame: int = 400
    """Seed points per frame on pixels above the LiDAR's coverage (sky, tall far structure), placed at 80 m."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_scene_settings(self.downscale, self.voxel_size, self.max_points, self.far_points_per_frame)

    def prepare(self, output: Path) -> Dict:
        # A plain SplitSpec: transforms.json records the split fields alone.
        split = SplitSpec(self.first, self.num_frames, self.subsample, self.test_every, self.test_offset, self.between)
        return prepare_kitti(
            self.root,
            self.sequence,
            output,
            split,
            self.downscale,
            self.voxel_size,
            self.max_points,
            far_points_per_frame=self.far_points_per_frame,
        )


def check_scene_settings(downscale, voxel_size, max_points, far_points_per_frame, max_depth: float = MAX_DEPTH) -> None:
    _check_int("--downscale", downscale, 1)
    _check_number("--voxel-size", voxel_size, 0.0, strict=False)
    _check_int("--max-points", max_points, 1)
    _check_int("--far-points-per-frame", far_points_per_frame, 0)
    _check_number("max_depth", max_depth, 0.0, strict=True)


def split_frames(n_raw: int, spec: SplitSpec) -> Tuple[List[int], List[int]]:
    """Raw frame indices of the train and test frames under `spec`; at least one of each, or a DataError."""
    check_split(spec)
    last = n_raw if spec.num_frames is None else min(n_raw, spec.first + spec.num_frames)
    kept = list(range(spec.first, last, spec.subsample))
    if not kept:
        raise DataError(
            f"--first {spec.first} / --num-frames {spec.num_frames}: no frames selected of the {n_raw} frames"
        )
    test = [f for i, f in enumerate(kept) if spec.is_test(i)]
    train = [f for i, f in enumerate(kept) if not spec.is_test(i)]
    if not test:
        offset = "" if spec.test_offset is None else f" / --test-offset {spec.test_offset}"
        raise DataError(
            f"--test-every {spec.test_every}{offset}: no test frame among the {len(kept)} kept frames "
            f"(--test-every must be at most {len(kept)}, or select more frames)"
        )
    if not train:
        raise DataError(f"--test-every {spec.test_every}: no training frame among the {len(kept)} kept frames")
    return train, test


def between_frames(n_raw: int, spec: SplitSpec) -> List[int]:
    """Raw frame indices of the selected range (--first, --num-frames) that `spec.subsample` skips: the second test
    set of `between`; a DataError when `between` is asked for and the subsample skips none."""
    if not spec.between:
        return []
    train, test = split_frames(n_raw, spec)
    last = n_raw if spec.num_frames is None else min(n_raw, spec.first + spec.num_frames)
    skipped = sorted(set(range(spec.first, last)) - set(train) - set(test))
    if not skipped:
        raise DataError(f"--between: --subsample {spec.subsample} skips no frame of {spec.first} .. {last - 1}")
    return skipped


CALIB_KEYS = ("P2", "Tr")


def read_calib(path: Path) -> Dict[str, np.ndarray]:
    """P2 (3x4) and Tr (4x4, velodyne -> rectified cam0) from a KITTI odometry calib.txt, checked: 12 finite
    numbers each, invertible intrinsics and rotation. Other keys (P0, P1, P3) are not used and not checked."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: not a readable text file ({err})") from err
    calib: Dict[str, np.ndarray] = {}
    lines: Dict[str, int] = {}
    for line_no, line in enumerate(text.splitlines(), 1):
        if ":" not in line:
            continue
        key, values = (part.strip() for part in line.split(":", 1))
        if key not in CALIB_KEYS:
            continue
        try:
            calib[key] = np.array([float(v) for v in values.split()])
        except ValueError as err:
            raise DataError(f"{path}:{line_no}: {key} is not a row of numbers ({err})") from err
        lines[key] = line_no
    for key in CALIB_KEYS:
        if key not in calib:
            raise DataError(f"{path}: missing or malformed {key} (need 12 numbers)")
        where = f"{path}:{lines[key]}"
        if calib[key].size != 12:
            raise DataError(f"{where}: missing or malformed {key} (need 12 numbers, got {calib[key].size})")
        if not np.isfinite(calib[key]).all():
            raise DataError(f"{where}: {key} holds NaN or inf")
    P2 = calib["P2"].reshape(3, 4)
    Tr = np.eye(4)
    Tr[:3] = calib["Tr"].reshape(3, 4)
    if np.linalg.matrix_rank(P2[:, :3]) < 3 or P2[0, 0] <= 0 or P2[1, 1] <= 0:
        raise DataError(f"{path}:{lines['P2']}: P2's intrinsics (its left 3x3 block) are singular or not positive")
    if np.linalg.matrix_rank(Tr[:3, :3]) < 3:
        raise DataError(f"{path}:{lines['Tr']}: Tr's rotation (its left 3x3 block) is singular")
    return {"P2": P2, "Tr": Tr}


def read_poses(path: Path) -> np.ndarray:
    """(F, 4, 4) T_w_cam0 from a KITTI poses file; every row checked (12 finite numbers, a rotation)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: poses file not found (KITTI ships poses for sequences 00-10 only)")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: not a readable text file ({err})") from err
    while lines and not lines[-1].strip():
        lines.pop()
    poses = np.tile(np.eye(4), (len(lines), 1, 1))
    for i, line in enumerate(lines):
        where = f"{path}:{i + 1}"
        try:
            values = np.array([float(v) for v in line.split()])
        except ValueError:
            raise DataError(f"{where}: not a row of numbers ({line.strip()[:60]!r})") from None
        if values.size != 12:  # an empty line included: poses pair with frames by line
            raise DataError(f"{where}: expected 12 numbers per line, got {values.size}")
        if not np.isfinite(values).all():
            raise DataError(f"{where}: pose holds NaN or inf")
        poses[i, :3] = values.reshape(3, 4)
        R = poses[i, :3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-2:
            raise DataError(f"{where}: the pose's left 3x3 block is not a rotation")
    if not len(poses):
        raise DataError(f"{path}: no poses")
    return poses


def scale_projection(P: np.ndarray, factor: int) -> np.ndarray:
    """Projection matrix for an image downscaled by an integer factor (area average of factor x factor blocks).

    With pixel centres at integer coordinates, u' = (u + 0.5) / factor - 0.5.
    """
    A = np.array([[1.0 / factor, 0, 0.5 / factor - 0.5], [0, 1.0 / factor, 0.5 / factor - 0.5], [0, 0, 1.0]])
    return A @ P


def downscale_image(image: np.ndarray, factor: int) -> np.ndarray:
    """Crop to a multiple of `factor`, then average factor x factor blocks."""
    if factor == 1:
        return image
    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    return cv2.resize(image[:h, :w], (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def project_lidar(points: np.ndarray, P: np.ndarray, Tr: np.ndarray, width: int, height: int):
    """Project velodyne points into the image of projection P.

    Returns (pixel rows, pixel cols, z, point indices) of the points in front of the camera and inside the image.
    z is camera-2 z-depth: the third row of P @ Tr @ X (P's third row is [0 0 1 t_z]).
    """
    X = np.concatenate([points[:, :3], np.ones((len(points), 1))], axis=1)
    uvz = X @ (P @ Tr).T
    z = uvz[:, 2]
    front = z > 1e-3
    u = np.floor(uvz[front, 0] / z[front] + 0.5).astype(np.int64)
    v = np.floor(uvz[front, 1] / z[front] + 0.5).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx = np.nonzero(front)[0][inside]
    return v[inside], u[inside], z[idx], idx


def lidar_depth_image(rows, cols, z, width: int, height: int) -> np.ndarray:
    """z-buffer: the nearest return per pixel, 0 where there is none."""
    depth = np.full(height * width, np.inf, dtype=np.float64)
    np.minimum.at(depth, rows * width + cols, z)
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)


def _image_size(path: Path) -> Tuple[int, int]:
    """(width, height) of a fully decoded image: a truncated or corrupt file fails here, before any output."""
    try:
        with Image.open(path) as image:
            image.load()
            return image.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise DataError(f"{path}: not a readable image ({err})") from err


def _check_scan(path: Path) -> None:
    size = path.stat().st_size
    if size == 0 or size % 16:
        raise DataError(
            f"{path}: {size} bytes is not a whole number of Velodyne points (4 float32 each: x, y, z, reflectance)"
        )


def prepare_kitti(
    kitti_root: Path,
    sequence: str,
    output: Path,
    split: SplitSpec = SplitSpec(),
    downscale: int = 1,
    voxel_size: float = 0.1,
    max_points: int = 300_000,
    max_depth: float = MAX_DEPTH,
    far_points_per_frame: int = 400,
    seed: int = 0,
) -> Dict:
    """Write a nerfstudio scene for a KITTI odometry sequence; returns the scene summary written to transforms.json.

    Every input the selected frames need (arguments, calibration, poses, images, scans, the output folder) is
    checked before anything is written; a problem is a DataError naming the file (and line) or the flag.
    """
    kitti_root, output = Path(kitti_root), Path(output)
    check_split(split)
    check_scene_settings(downscale, voxel_size, max_points, far_points_per_frame, max_depth)
    seq_dir, calib, poses, image_files = _read_sequence(kitti_root, sequence)
    train, test = split_frames(len(image_files), split)
    between = between_frames(len(image_files), split)
    frames = sorted(train + test + between)
    scan_files, (width, height) = _check_frames(seq_dir, image_files, frames, downscale)
    ensure_writable_dir(output, "scene folder")

    cam = _camera2(calib, downscale, width, height)
    rng = np.random.default_rng(seed)
    out_frames, points_world, colors = _write_frames(
        output, sequence, frames, set(between), image_files, scan_files, poses, cam, downscale, max_depth,
        far_points_per_frame, rng,
    )  # fmt: skip
    xyz, rgb = _voxel_downsample(np.concatenate(points_world), np.concatenate(colors), voxel_size)
    if len(xyz) > max_points:
        keep = rng.choice(len(xyz), max_points, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    write_ply_points(output / "points3D.ply", xyz, rgb)

    names = {f: f"images/{image_files[f].stem}.png" for f in frames}
    meta = {
        **_camera_fields(cam),
        "frames": out_frames,
        "ply_file_path": "points3D.ply",
        "train_filenames": [names[f] for f in train],
        "val_filenames": [names[f] for f in test],
        "test_filenames": [names[f] for f in test],
        **({"between_filenames": [names[f] for f in between]} if between else {}),
        "reliable_depth": {
            "source": "kitti-odometry",
            "kitti_root": str(kitti_root),
            "sequence": sequence,
            "split": split.record(),
            "downscale": downscale,
            "lidar_depth_dir": "lidar_depth",
            "num_seed_points": int(len(xyz)),
        },
    }
    write_json(output / "transforms.json", meta)  # written last: its presence marks a complete scene
    return meta


def _read_sequence(kitti_root: Path, sequence: str) -> Tuple[Path, Dict, np.ndarray, List[Path]]:
    """(sequence folder, calibration, poses, images) of a sequence, checked: images pair with poses by position."""
    seq_dir = kitti_root / "sequences" / sequence
    if not seq_dir.is_dir():
        known = (
            sorted(p.name for p in (kitti_root / "sequences").glob("*")) if (kitti_root / "sequences").is_dir() else []
        )
        raise DataError(f"{seq_dir}: unknown sequence {sequence!r} (sequences found: {known or 'none'})")
    calib = read_calib(seq_dir / "calib.txt")
    poses_file = kitti_root / "poses" / f"{sequence}.txt"
    poses = read_poses(poses_file)
    image_dir = seq_dir / "image_2"
    image_files = sorted(image_dir.glob("*.png"))
    if not image_files:
        raise DataError(f"{image_dir}: no PNG images")
    # Poses pair with images by position (line i = image i); a hole in the numbering would shift every later pose.
    for i, path in enumerate(image_files):
        if path.stem.isdigit() and int(path.stem) != i:
            raise DataError(
                f"{image_dir / (f'{i:0{len(path.stem)}d}' + path.suffix)}: image missing "
                f"(found {path.name} in its place; images pair with poses by position)"
            )
    if len(poses) < len(image_files):
        raise DataError(f"{poses_file}: {len(poses)} poses for {len(image_files)} images")
    if not (seq_dir / "times.txt").exists():
        raise DataError(f"{seq_dir / 'times.txt'}: timestamps file not found")
    return seq_dir, calib, poses, image_files


def _check_frames(
    seq_dir: Path, image_files: List[Path], frames: List[int], downscale: int
) -> Tuple[Dict[int, Path], Tuple[int, int]]:
    """({frame: its scan}, (width, height)) of the selected frames, every scan and image checked before any output."""
    scan_files = {}
    width = height = None
    for f in frames:
        scan = seq_dir / "velodyne" / f"{image_files[f].stem}.bin"
        if not scan.exists():
            raise DataError(f"{scan}: LiDAR scan not found for image {image_files[f]}")
        _check_scan(scan)
        scan_files[f] = scan
        size = _image_size(image_files[f])
        if width is None:
            width, height = size
        elif size != (width, height):
            raise DataError(f"{image_files[f]}: size {size[0]}x{size[1]} differs from {width}x{height}")
    if width < downscale or height < downscale:
        raise DataError(f"--downscale {downscale}: larger than the {width}x{height} images")
    return scan_files, (width, height)


@dataclass(frozen=True)
class _Camera2:
    """Camera 2 at the written image size: its projection and intrinsics, LiDAR to cam0, and cam2 in cam0."""

    P2: np.ndarray
    K: np.ndarray
    Tr: np.ndarray
    T_cam0_cam2: np.ndarray
    width: int
    height: int


def _camera2(calib: Dict, downscale: int, width: int, height: int) -> _Camera2:
    """Camera 2's geometry for images downscaled by `downscale` from width x height."""
    P2_full, Tr = calib["P2"], calib["Tr"]
    P2 = scale_projection(P2_full, downscale)
    # Camera 2 sits at K^-1 P2[:, 3] in rectified cam0 coordinates (rectified cameras share R = I).
    T_cam2_cam0 = np.eye(4)
    T_cam2_cam0[:3, 3] = np.linalg.solve(P2_full[:, :3], P2_full[:, 3])
    return _Camera2(P2, P2[:, :3], Tr, np.linalg.inv(T_cam2_cam0), width // downscale, height // downscale)


def _write_frames(
    output,
    sequence,
    frames,
    between_set,
    image_files,
    scan_files,
    poses,
    cam: _Camera2,
    downscale,
    max_depth,
    far_points_per_frame,
    rng,
) -> Tuple[List[Dict], List[np.ndarray], List[np.ndarray]]:
    """Each frame's image and LiDAR depth written; its transforms.json entry, and its seed points (world) and colours.

    Frames in `between_set` seed nothing (nor draw from `rng`): a second test set.
    """
    points_world, colors = [], []
    out_frames = []
    for f in tqdm(frames, desc=f"prepare-kitti {sequence}", unit="frame"):
        stem = image_files[f].stem
        image = downscale_image(np.asarray(load_image(image_files[f], "RGB")), downscale)
        scan = load_velo_scan(scan_files[f])
        rows, cols, z, idx = project_lidar(scan, cam.P2, cam.Tr, cam.width, cam.height)
        write_image(output / "images" / f"{stem}.png", image)
        write_npy(output / "lidar_depth" / f"{stem}.npy", lidar_depth_image(rows, cols, z, cam.width, cam.height))
        c2w = poses[f] @ cam.T_cam0_cam2 @ OPENCV_TO_OPENGL
        out_frames.append({"file_path": f"images/{stem}.png", "transform_matrix": c2w.tolist(), "kitti_frame": f})
        if f in between_set:
            continue  # a second test set: none of its geometry seeds a model (nor draws from the seed RNG)
        near = z <= max_depth
        xyz_cam0 = np.concatenate([scan[idx[near], :3], np.ones((near.sum(), 1))], 1) @ cam.Tr.T
        points_world.append((xyz_cam0 @ poses[f].T)[:, :3])
        colors.append(image[rows[near], cols[near]])
        far_xyz, far_rgb = _far_seed_points(image, rows, cols, cam.K, max_depth, far_points_per_frame, rng)
        points_world.append((far_xyz @ cam.T_cam0_cam2.T @ poses[f].T)[:, :3])
        colors.append(far_rgb)
    return out_frames, points_world, colors


def _camera_fields(cam: _Camera2) -> Dict:
    """transforms.json's camera: nerfstudio's OPENCV model with no distortion (KITTI's images are rectified)."""
    K = cam.K
    return {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        # KITTI (OpenCV) puts pixel centres at integers, nerfstudio and gsplat at +0.5.
        "cx": float(K[0, 2]) + 0.5,
        "cy": float(K[1, 2]) + 0.5,
        "w": int(cam.width),
        "h": int(cam.height),
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
    }


def _far_seed_points(image, rows, cols, K, depth: float, count: int, rng) -> Tuple[np.ndarray, np.ndarray]:
    """Seed points for what the LiDAR never sees: pixels above its coverage in each column, placed at `depth`.

    KITTI's Velodyne covers only the lower part of the image, and Splatfacto can only refine Gaussians it starts
    with, so sky and tall far structure would otherwise start empty. Returns camera-2 homogeneous points (n, 4)
    and their image colours.
    """
    height, width = image.shape[:2]
    top = np.full(width, height)
    np.minimum.at(top, cols, rows)  # first LiDAR row per column
    candidates = np.argwhere(np.arange(height)[:, None] < top[None, :])
    if count <= 0 or len(candidates) == 0:
        return np.zeros((0, 4)), np.zeros((0, 3), np.uint8)
    pick = candidates[rng.choice(len(candidates), min(count, len(candidates)), replace=False)]
    v, u = pick[:, 0], pick[:, 1]
    # Pixel centres (OpenCV convention) back-projected to z = depth.
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float)).T
    xyz = np.concatenate([rays * depth, np.ones((len(u), 1))], axis=1)
    return xyz, image[v, u]


def _voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> Tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel: the mean position and colour of the points inside it."""
    if voxel <= 0:
        return xyz, rgb
    keys = np.floor(xyz / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    mean_xyz = np.zeros((len(counts), 3))
    mean_rgb = np.zeros((len(counts), 3))
    np.add.at(mean_xyz, inverse, xyz)
    np.add.at(mean_rgb, inverse, rgb.astype(np.float64))
    return mean_xyz / counts[:, None], np.round(mean_rgb / counts[:, None]).astype(np.uint8)
