"""KITTI odometry -> a nerfstudio scene with the paper's sparse split, projected LiDAR depth and LiDAR seed points.

Layout read (pykitti's): ROOT/sequences/SEQ/{image_2/*.png, velodyne/*.bin, calib.txt} and ROOT/poses/SEQ.txt
(T_w_cam0 per frame, 3x4 row-major). Layout written (SCENE):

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
import pykitti
import tyro
from tqdm import tqdm
from typing_extensions import Annotated

from reliable_depth.io import DataError, write_image, write_json, write_npy, write_ply_points

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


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
    """Voxel size in metres for the accumulated LiDAR seed points."""
    max_points: int = 300_000
    """Random subset of at most this many seed points."""
    far_points_per_frame: int = 400
    """Seed points per frame on pixels above the LiDAR's coverage (sky, tall far structure), placed at 80 m."""

    def prepare(self, output: Path) -> Dict:
        # A plain SplitSpec: transforms.json records the split fields alone.
        split = SplitSpec(self.first, self.num_frames, self.subsample, self.test_every)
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


def split_frames(n_raw: int, spec: SplitSpec) -> Tuple[List[int], List[int]]:
    """Raw frame indices of the train and test frames under `spec`."""
    if spec.subsample < 1 or spec.test_every < 2:
        raise ValueError("subsample must be >= 1 and test_every >= 2")
    last = n_raw if spec.num_frames is None else min(n_raw, spec.first + spec.num_frames)
    kept = list(range(spec.first, last, spec.subsample))
    if not kept:
        raise DataError(f"no frames selected: first={spec.first} num_frames={spec.num_frames} of {n_raw} frames")
    test = [f for i, f in enumerate(kept) if (i + 1) % spec.test_every == 0]
    train = [f for i, f in enumerate(kept) if (i + 1) % spec.test_every != 0]
    return train, test


def read_calib(path: Path) -> Dict[str, np.ndarray]:
    """P0..P3 (3x4) and Tr (4x4, velodyne -> rectified cam0) from a KITTI odometry calib.txt."""
    if not path.exists():
        raise DataError(f"{path}: calibration file not found")
    calib: Dict[str, np.ndarray] = {}
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        try:
            calib[key.strip()] = np.array([float(v) for v in values.split()])
        except ValueError as err:
            raise DataError(f"{path}:{line_no}: not a row of numbers ({err})") from err
    for key in ("P2", "Tr"):
        if key not in calib or calib[key].size != 12:
            raise DataError(f"{path}: missing or malformed {key} (need 12 numbers)")
    Tr = np.eye(4)
    Tr[:3] = calib["Tr"].reshape(3, 4)
    return {"P2": calib["P2"].reshape(3, 4), "Tr": Tr}


def read_poses(path: Path) -> np.ndarray:
    """(F, 4, 4) T_w_cam0 from a KITTI poses file."""
    if not path.exists():
        raise DataError(f"{path}: poses file not found (KITTI ships poses for sequences 00-10 only)")
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 12:
        raise DataError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows.reshape(-1, 3, 4)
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


def prepare_kitti(
    kitti_root: Path,
    sequence: str,
    output: Path,
    split: SplitSpec = SplitSpec(),
    downscale: int = 1,
    voxel_size: float = 0.1,
    max_points: int = 300_000,
    max_depth: float = 80.0,
    far_points_per_frame: int = 400,
    seed: int = 0,
) -> Dict:
    """Write a nerfstudio scene for a KITTI odometry sequence; returns the scene summary written to transforms.json."""
    kitti_root, output = Path(kitti_root), Path(output)
    seq_dir = kitti_root / "sequences" / sequence
    if not seq_dir.is_dir():
        known = (
            sorted(p.name for p in (kitti_root / "sequences").glob("*")) if (kitti_root / "sequences").is_dir() else []
        )
        raise DataError(f"{seq_dir}: unknown sequence {sequence!r} (sequences found: {known or 'none'})")
    read_calib(seq_dir / "calib.txt")  # validate first: pykitti raises a bare KeyError on a malformed file
    n_poses = len(read_poses(kitti_root / "poses" / f"{sequence}.txt"))  # pykitti only prints if it is missing
    image_files = sorted((seq_dir / "image_2").glob("*.png"))
    if not image_files:
        raise DataError(f"{seq_dir / 'image_2'}: no PNG images")
    if n_poses < len(image_files):
        raise DataError(f"{kitti_root / 'poses' / (sequence + '.txt')}: {n_poses} poses for {len(image_files)} images")
    if not (seq_dir / "times.txt").exists():
        raise DataError(f"{seq_dir / 'times.txt'}: timestamps file not found (pykitti needs it)")
    train, test = split_frames(len(image_files), split)
    frames = sorted(train + test)
    for f in frames:  # pykitti pairs images and scans by sorted position, so check names before reading
        scan = seq_dir / "velodyne" / f"{image_files[f].stem}.bin"
        if not scan.exists():
            raise DataError(f"{scan}: LiDAR scan not found for image {image_files[f]}")
    kitti = pykitti.odometry(str(kitti_root), sequence, frames=frames)
    if [Path(p).stem for p in kitti.velo_files] != [image_files[f].stem for f in frames]:
        raise DataError(f"{seq_dir / 'velodyne'}: scans do not match image_2 one to one (a scan is missing)")

    P2_full = kitti.calib.P_rect_20
    Tr = kitti.calib.T_cam0_velo
    P2 = scale_projection(P2_full, downscale)
    K = P2[:, :3]
    # Camera 2 sits at K^-1 P2[:, 3] in rectified cam0 coordinates (rectified cameras share R = I).
    T_cam2_cam0 = np.eye(4)
    T_cam2_cam0[:3, 3] = np.linalg.solve(P2_full[:, :3], P2_full[:, 3])
    T_cam0_cam2 = np.linalg.inv(T_cam2_cam0)

    rng = np.random.default_rng(seed)
    points_world, colors = [], []
    out_frames = []
    height = width = None
    for i, f in enumerate(tqdm(frames, desc=f"prepare-kitti {sequence}", unit="frame")):
        stem = image_files[f].stem
        image = downscale_image(np.asarray(kitti.get_cam2(i).convert("RGB")), downscale)
        if height is None:
            height, width = image.shape[:2]
        elif image.shape[:2] != (height, width):
            raise DataError(f"{image_files[f]}: size {image.shape[1]}x{image.shape[0]} differs from {width}x{height}")
        scan = kitti.get_velo(i)
        rows, cols, z, idx = project_lidar(scan, P2, Tr, width, height)
        write_image(output / "images" / f"{stem}.png", image)
        write_npy(output / "lidar_depth" / f"{stem}.npy", lidar_depth_image(rows, cols, z, width, height))
        near = z <= max_depth
        xyz_cam0 = np.concatenate([scan[idx[near], :3], np.ones((near.sum(), 1))], 1) @ Tr.T
        points_world.append((xyz_cam0 @ kitti.poses[i].T)[:, :3])
        colors.append(image[rows[near], cols[near]])
        far_xyz, far_rgb = _far_seed_points(image, rows, cols, K, max_depth, far_points_per_frame, rng)
        points_world.append((far_xyz @ T_cam0_cam2.T @ kitti.poses[i].T)[:, :3])
        colors.append(far_rgb)
        c2w = kitti.poses[i] @ T_cam0_cam2 @ OPENCV_TO_OPENGL
        out_frames.append({"file_path": f"images/{stem}.png", "transform_matrix": c2w.tolist(), "kitti_frame": f})

    xyz, rgb = _voxel_downsample(np.concatenate(points_world), np.concatenate(colors), voxel_size)
    if len(xyz) > max_points:
        keep = rng.choice(len(xyz), max_points, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    write_ply_points(output / "points3D.ply", xyz, rgb)

    names = {f: f"images/{image_files[f].stem}.png" for f in frames}
    meta = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        # KITTI (OpenCV) puts pixel centres at integers, nerfstudio and gsplat at +0.5.
        "cx": float(K[0, 2]) + 0.5,
        "cy": float(K[1, 2]) + 0.5,
        "w": int(width),
        "h": int(height),
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": out_frames,
        "ply_file_path": "points3D.ply",
        "train_filenames": [names[f] for f in train],
        "val_filenames": [names[f] for f in test],
        "test_filenames": [names[f] for f in test],
        "reliable_depth": {
            "source": "kitti-odometry",
            "kitti_root": str(kitti_root),
            "sequence": sequence,
            "split": asdict(split),
            "downscale": downscale,
            "lidar_depth_dir": "lidar_depth",
            "num_seed_points": int(len(xyz)),
        },
    }
    write_json(output / "transforms.json", meta)  # written last: its presence marks a complete scene
    return meta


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
