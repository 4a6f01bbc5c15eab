"""The compiled CPU compositing kernel (composite.cpp), built on first use with the system C++ compiler and cached.

`load_composite_kernel()` returns a `CompositeKernel` (forward and backward on torch tensors), or None, with the
reason in `LOAD_ERROR`, when there is no compiler or the build fails; the rasterizer then composites with its
pure-torch path. The source has no torch headers and a plain C ABI, so it builds in about a second and loads with
ctypes (no Python extension, no ninja, no coupling to torch's C++ ABI). The library is cached under
`$RELIABLE_DEPTH_KERNEL_CACHE` (default `$XDG_CACHE_HOME/reliable_depth` or `~/.cache/reliable_depth`), named by
the hash of its source and compiler flags: an edited source builds anew, an unchanged one loads at once.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor

SOURCE = Path(__file__).resolve().parent / "composite.cpp"
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread")
_KERNEL = None
_TRIED = False
LOAD_ERROR: Optional[str] = None
"""Why the kernel is not available (None while it is, or before the first load)."""


def cache_dir() -> Path:
    if os.environ.get("RELIABLE_DEPTH_KERNEL_CACHE"):
        return Path(os.environ["RELIABLE_DEPTH_KERNEL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "reliable_depth"


def build(compiler: str) -> Path:
    """The shared library for this source and compiler, compiled unless already cached."""
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join((compiler,) + FLAGS).encode()).hexdigest()[:16]
    target = cache_dir() / f"composite_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name, then rename: concurrent first uses never load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *FLAGS, str(SOURCE), "-o", tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {SOURCE}: {proc.stderr.strip()[-1500:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


class CompositeKernel:
    """ctypes bindings of composite.cpp's forward and backward for float32 and float64 CPU tensors."""

    def __init__(self, path: Path):
        self.path = path
        self.lib = ctypes.CDLL(str(path))
        p, i = ctypes.c_void_p, ctypes.c_int64
        for suffix in ("f32", "f64"):
            fwd = getattr(self.lib, f"rd_composite_forward_{suffix}")
            fwd.argtypes = [p] * 8 + [i] * 6 + [p] * 3
            fwd.restype = None
            bwd = getattr(self.lib, f"rd_composite_backward_{suffix}")
            bwd.argtypes = [p] * 8 + [i] * 6 + [p] * 5
            bwd.restype = None

    @staticmethod
    def _ptrs(*tensors: Tensor):
        for t in tensors:
            if t.device.type != "cpu" or not t.is_contiguous():
                raise ValueError("composite kernel: inputs must be contiguous CPU tensors")
        return [ctypes.c_void_p(t.data_ptr()) for t in tensors]

    def _suffix(self, dtype: torch.dtype) -> str:
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"composite kernel: float32 or float64 tensors, not {dtype}")
        return "f32" if dtype == torch.float32 else "f64"

    def forward(self, means2d, conics, colors, opacities, extents, offsets, ids, order, width, height, tile_size):
        """Colours [H, W, D], final transmittance [H, W] and one past the last contributing intersection [H, W]."""
        D = colors.shape[1]
        out_colors = colors.new_zeros(height, width, D)
        out_T = colors.new_ones(height, width)
        last = torch.zeros(height, width, dtype=torch.int64)
        fn = getattr(self.lib, f"rd_composite_forward_{self._suffix(colors.dtype)}")
        ptrs = self._ptrs(means2d, conics, colors, opacities, extents, offsets, ids, order)
        fn(
            *ptrs,
            len(order),
            D,
            width,
            height,
            tile_size,
            torch.get_num_threads(),
            *self._ptrs(out_colors, out_T, last),
        )
        return out_colors, out_T, last

    def backward(
        self, means2d, conics, colors, opacities, extents, offsets, ids, order, width, height, tile_size,
        T_final, last, v_colors, v_alphas,
    ) -> Tensor:  # fmt: skip
        """Per-intersection gradients [M, 8 + D]: xy (2), conic (3), colour (D), opacity (1), |xy| (2)."""
        D = colors.shape[1]
        v_isect = colors.new_zeros(len(ids), 8 + D)
        fn = getattr(self.lib, f"rd_composite_backward_{self._suffix(colors.dtype)}")
        ptrs = self._ptrs(means2d, conics, colors, opacities, extents, offsets, ids, order)
        tail = self._ptrs(T_final, last, v_colors, v_alphas, v_isect)
        fn(*ptrs, len(order), D, width, height, tile_size, torch.get_num_threads(), *tail)
        return v_isect


def load_composite_kernel() -> Optional[CompositeKernel]:
    """The compiled kernel, or None when it cannot be built here (reason in LOAD_ERROR)."""
    global _KERNEL, _TRIED, LOAD_ERROR
    if _TRIED:
        return _KERNEL
    _TRIED = True
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        LOAD_ERROR = f"no C++ compiler ({compiler!r} not on PATH)"
        return None
    try:
        _KERNEL = CompositeKernel(build(compiler))
    except (OSError, RuntimeError, AttributeError) as err:  # a broken toolchain must not stop CPU training
        LOAD_ERROR = f"build or load failed: {err}"
        _KERNEL = None
    return _KERNEL
