"""Atomic file output and the few readers every stage shares.

Every file a stage produces is written to a temporary name beside its target and renamed into place, so an
interrupted run never leaves a truncated file where a finished one is expected.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Tuple

import cv2
import numpy as np


class DataError(ValueError):
    """Bad or missing input data; the message names the file and the problem."""


def one_line_data_errors() -> None:
    """In nerfstudio's commands (ns-train, ns-eval, ns-viewer), a DataError ends the process with its one line and
    exit code 2 instead of a traceback (the reliable-depth commands catch it themselves)."""
    import sys

    previous = sys.excepthook

    def hook(kind, err, tb):
        if issubclass(kind, DataError):
            print(f"error: {err}", file=sys.stderr, flush=True)
            os._exit(2)
        previous(kind, err, tb)

    if Path(sys.argv[0]).name.startswith("ns-") and getattr(sys.excepthook, "__name__", "") != "hook":
        sys.excepthook = hook


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix); rename it to `path` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DataError(f"{path}: could not be written, no space left ({err.strerror})") from None
        raise
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def json_number(value: Any) -> Optional[float]:
    """A finite float, or None where the value is missing or not finite: how a record says "n/a" in JSON."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def relative(path: Path, folder: Path, resolve: bool = False) -> str:
    """`path` relative to `folder`, as a record stores it: the record then reads the same from any cwd and moves
    with its folder.

    resolve=False works on the spelled paths (os.path.abspath: `..` collapsed as text, symbolic links kept);
    resolve=True follows symbolic links on both sides first (Path.resolve), so the real locations are related.
    """
    if resolve:
        return os.path.relpath(Path(path).resolve(), Path(folder).resolve())
    return os.path.relpath(os.path.abspath(path), os.path.abspath(folder))


def _json_safe(data: Any, path: Path, where: str = "") -> Any:
    """numpy scalars become Python numbers and paths strings; NaN and inf are refused (JSON has neither, and
    writing them as null would hide a bug: a record that means "n/a" writes None)."""
    if isinstance(data, dict):
        return {str(k): _json_safe(v, path, f"{where}.{k}" if where else str(k)) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_json_safe(v, path, f"{where}[{i}]") for i, v in enumerate(data)]
    if isinstance(data, np.ndarray):
        return _json_safe(data.tolist(), path, where)
    if isinstance(data, np.generic):
        data = data.item()
    if isinstance(data, float) and not math.isfinite(data):
        raise DataError(f"{path}: refusing to write {data} at {where or 'the top level'} (JSON has no NaN or inf)")
    if isinstance(data, Path):
        return str(data)
    return data


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path, data: Any) -> None:
    """Atomic JSON; a NaN or inf anywhere is a DataError naming the file and the key path (nothing is written)."""
    text = json.dumps(_json_safe(data, Path(path)), indent=2, allow_nan=False) + "\n"
    write_text(path, text)


def read_json(path: Path) -> Any:
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err})") from err


def write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


def write_image(path: Path, image: np.ndarray) -> None:
    """Write an RGB (H, W, 3) or single-channel image; uint8 or uint16."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"{path}: could not write image")


def read_image(path: Path) -> np.ndarray:
    """Read an image as RGB uint8 (H, W, 3)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image not found")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{path}: not a readable image (truncated or corrupt)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def sha1_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha1 of a file's bytes (what keys a derived file to the content it came from)."""
    digest = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


HASHES: Dict[str, Tuple[int, int, int, int, str]] = {}
"""sha256 of files already read in this process, by resolved path, with the `stat_key` they had then."""


RACY_NS = 2_000_000_000
"""A file changed less than this long ago is hashed again next time (as git's "racily clean" entries): the kernel
stamps times at a coarse clock, so a second same-size write within one tick would keep every `stat_key` field."""


def stat_key(st: os.stat_result) -> Tuple[int, int, int, int]:
    """What must be unchanged for a hash taken earlier to stand: size, mtime, ctime and inode. mtime alone misses an
    edit that keeps it (`cp -p`, `rsync -a`, `tar x`, `os.utime`, coarse timestamps); ctime cannot be set back by a
    user (writing a file or its times sets it to now) and the inode changes when a file is replaced."""
    return (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)


def file_hash(path: Path) -> str:
    """sha256 of a file's bytes (what stage keys and records are made of); `stat_key` only decides whether a hash
    taken earlier (`HASHES`) can be reused."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    where = str(path.resolve())
    cached = HASHES.get(where)
    if cached is not None and tuple(cached[:4]) == stat_key(st):
        return cached[4]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    if time.time_ns() - st.st_ctime_ns > RACY_NS:
        HASHES[where] = (*stat_key(st), h.hexdigest())
    return h.hexdigest()


SOURCE_SUFFIXES = (".py", ".cpp", ".h")


def code_identity(root: Optional[Path] = None) -> Dict[str, Any]:
    """Which code made a result: the package version and a digest of its source files (Python and the compiled
    kernels' C++) below `root` (default: this package), so results of different code are told apart even without
    git (the GPU machine gets a copy of the checkout)."""
    from reliable_depth import __version__

    root = Path(root or Path(__file__).resolve().parent)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.suffix in SOURCE_SUFFIXES and "__pycache__" not in p.parts):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return {"version": __version__, "source": h.hexdigest()[:12]}


def ensure_writable_dir(path: Path, what: str = "output folder") -> Path:
    """Create folder `path` (and its parents) and check that files can be created in it, before any work starts.

    DataError naming `path` and `what` when it is a file, is below a file, or is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{path}: {what} is a file, not a folder")
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise DataError(f"{path}: {what} is below a file ({existing})")
    try:
        path.mkdir(parents=True, exist_ok=True)
        # A real probe: permission bits say nothing under root or on a read-only mount.
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise DataError(f"{path}: {what} is not writable ({err.strerror or err})") from err
    return path


def read_depth(path: Path) -> np.ndarray:
    """Read a float32 depth map (H, W) in metres from .npy (0 = invalid)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: depth map not found")
    try:
        depth = np.load(path)
    except (ValueError, OSError) as err:
        raise DataError(f"{path}: not a readable .npy file ({err})") from err
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise DataError(f"{path}: expected a 2-D float depth map, got shape {depth.shape} dtype {depth.dtype}")
    return depth.astype(np.float32, copy=False)


def read_mask(path: Path) -> np.ndarray:
    """Read a binary mask PNG (0 / 255) as bool (H, W)."""
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise DataError(f"{path}: mask missing or not a readable image")
    if mask.ndim != 2:
        raise DataError(f"{path}: a mask must be single-channel, got shape {mask.shape}")
    values = np.unique(mask)
    if not np.isin(values, (0, 255)).all():
        raise DataError(f"{path}: a mask must hold only 0 and 255, found values {values[:8].tolist()}")
    return mask == 255


def write_mask(path: Path, mask: np.ndarray) -> None:
    write_image(path, (mask.astype(np.uint8) * 255))


def write_ply_points(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY with float xyz and uchar colours (what nerfstudio's seed-point loader reads)."""
    vertex = np.empty(
        len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    vertex["x"], vertex["y"], vertex["z"] = xyz.T.astype(np.float32)
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T.astype(np.uint8)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(vertex.tobytes())
