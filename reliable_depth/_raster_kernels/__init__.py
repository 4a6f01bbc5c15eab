"""The compiled CPU kernels (compositing, projection, SH, tile intersection, SSIM), built on first use with the system
C++ compiler and cached.

`load_composite_kernel()` returns a `CompositeKernel` (each kernel's forward and backward on torch tensors), or None,
with the reason in `LOAD_ERROR`, when there is no compiler or the build fails; the rasterizer then runs its
pure-torch path. The sources have no torch headers and a plain C ABI, so they build in a few seconds and load with
ctypes (no Python extension, no ninja, no coupling to torch's C++ ABI). The library is cached under
`$RELIABLE_DEPTH_KERNEL_CACHE` (default `$XDG_CACHE_HOME/reliable_depth` or `~/.cache/reliable_depth`), named by
the hash of its sources, compiler flags and this CPU's flags (the build targets the machine it runs on): an edited
source builds anew, an unchanged one loads at once.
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

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "composite.cpp"
SOURCES = (SOURCE, HERE / "project.cpp", HERE / "tiles.cpp", HERE / "ssim.cpp")
HEADERS = (HERE / "common.h", HERE / "composite_avx2.h")
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-march=native", "-fno-math-errno")
_KERNEL = None
_TRIED = False
LOAD_ERROR: Optional[str] = None
"""Why the kernel is not available (None while it is, or before the first load)."""


def cache_dir() -> Path:
    if os.environ.get("RELIABLE_DEPTH_KERNEL_CACHE"):
        return Path(os.environ["RELIABLE_DEPTH_KERNEL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "reliable_depth"


def _cpu_flags() -> str:
    """This CPU's feature flags (-march=native builds for them): a cache shared with another CPU builds anew."""
    try:
        return next((x for x in Path("/proc/cpuinfo").read_text().splitlines() if x.startswith("flags")), "")
    except OSError:
        return ""


def build(compiler: str) -> Path:
    """The shared library for these sources and compiler, compiled unless already cached: with OpenMP (torch's
    threads) where the compiler has it, else with std::threads."""
    try:
        return _build(compiler, FLAGS + ("-fopenmp",))
    except RuntimeError:
        return _build(compiler, FLAGS)


def _build(compiler: str, flags) -> Path:
    text = b"".join(p.read_bytes() for p in SOURCES + HEADERS) + " ".join((compiler,) + tuple(flags)).encode()
    key = hashlib.sha256(text + _cpu_flags().encode()).hexdigest()[:16]
    target = cache_dir() / f"composite_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name, then rename: concurrent first uses never load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *flags, *map(str, SOURCES), "-o", tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {HERE}: {proc.stderr.strip()[-1500:]}")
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
        p, i, d = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
        signatures = {
            "rd_composite_forward": [p] * 8 + [i] * 6 + [p] * 4 + [i],
            "rd_composite_backward": [p] * 8 + [i] * 6 + [p] * 6 + [i],
            "rd_project_forward": [p] * 5 + [i] * 4 + [d] * 3 + [i] + [p] * 5,
            "rd_project_backward": [p] * 5 + [i] * 4 + [d] * 3 + [i] + [p] * 7,
            "rd_sh_forward": [i] * 4 + [p, i, p, p, i, p],
            "rd_sh_backward": [i] * 4 + [p, i, p, p, p, i, p, p],
            "rd_count_tiles": [p, p] + [i] * 4 + [p],
            "rd_fill_tiles": [p, p, p] + [i] * 4 + [p, p],
            "rd_ssim_forward": [p, p, i, i, i, p, d, d, i, p, p],
            "rd_ssim_backward": [p, p, i, i, i, p, p, d, i, p],
        }
        for name, argtypes in signatures.items():
            for suffix in ("f32", "f64"):
                fn = getattr(self.lib, f"{name}_{suffix}")
                fn.argtypes = argtypes
                fn.restype = None

    def _fn(self, name: str, dtype: torch.dtype):
        return getattr(self.lib, f"{name}_{self._suffix(dtype)}")

    @staticmethod
    def _ptrs(*tensors: Optional[Tensor]):
        for t in tensors:
            if t is not None and (t.device.type != "cpu" or not t.is_contiguous()):
                raise ValueError("composite kernel: inputs must be contiguous CPU tensors")
        return [ctypes.c_void_p(None if t is None else t.data_ptr()) for t in tensors]

    def _suffix(self, dtype: torch.dtype) -> str:
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"composite kernel: float32 or float64 tensors, not {dtype}")
        return "f32" if dtype == torch.float32 else "f64"

    def forward(
        self, means2d, conics, colors, opacities, extents, offsets, ids, order, width, height, tile_size, cull=True
    ):
        """Colours [H, W, D], final transmittance [H, W], one past the last contributing intersection [H, W] and
        the reach masks [M, 2] (int32 bits, for `backward`). `cull=False` (tests) leaves out the opacity-aware ellipse
        cut: every pixel within the extents goes to the rules."""
        D = colors.shape[1]
        out_colors = colors.new_zeros(height, width, D)
        out_T = colors.new_ones(height, width)
        last = torch.zeros(height, width, dtype=torch.int64)
        reach = torch.zeros(len(ids), 2, dtype=torch.int32)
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
            *self._ptrs(out_colors, out_T, last, reach),
            int(cull),
        )
        return out_colors, out_T, last, reach

    def backward(
        self, means2d, conics, colors, opacities, extents, offsets, ids, order, width, height, tile_size,
        T_final, last, reach, v_colors, v_alphas, cull=True,
    ) -> Tensor:  # fmt: skip
        """Per-intersection gradients [M, 8 + D]: xy (2), conic (3), colour (D), opacity (1), |xy| (2); `reach`:
        the forward's masks of the same inputs."""
        D = colors.shape[1]
        v_isect = colors.new_zeros(len(ids), 8 + D)
        fn = getattr(self.lib, f"rd_composite_backward_{self._suffix(colors.dtype)}")
        ptrs = self._ptrs(means2d, conics, colors, opacities, extents, offsets, ids, order)
        tail = self._ptrs(T_final, last, v_colors, v_alphas, reach, v_isect)
        fn(*ptrs, len(order), D, width, height, tile_size, torch.get_num_threads(), *tail, int(cull))
        return v_isect

    def project_forward(self, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, compensations):
        """gsplat's fully_fused_projection (pinhole): radii [C, N] int32, means2d, depths, conics, compensations."""
        C, N, dt = viewmats.shape[0], means.shape[0], means.dtype
        radii = torch.empty(C, N, dtype=torch.int32)
        means2d, depths, conics = means.new_empty(C, N, 2), means.new_empty(C, N), means.new_empty(C, N, 3)
        comps = means.new_empty(C, N) if compensations else None
        self._fn("rd_project_forward", dt)(
            *self._ptrs(means, quats, scales, viewmats, Ks), C, N, width, height, eps2d, near, far,
            torch.get_num_threads(), *self._ptrs(radii, means2d, depths, conics, comps),
        )  # fmt: skip
        return radii, means2d, depths, conics, comps

    def project_backward(self, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, v_m2d, v_d, v_con,
                         v_comp):  # fmt: skip
        """Gradients [C, N, 3], [C, N, 4], [C, N, 3] of means, quats and scales, per camera."""
        C, N, dt = viewmats.shape[0], means.shape[0], means.dtype
        v_means, v_quats, v_scales = means.new_empty(C, N, 3), means.new_empty(C, N, 4), means.new_empty(C, N, 3)
        self._fn("rd_project_backward", dt)(
            *self._ptrs(means, quats, scales, viewmats, Ks), C, N, width, height, eps2d, near, far,
            torch.get_num_threads(), *self._ptrs(v_m2d, v_d, v_con, v_comp, v_means, v_quats, v_scales),
        )  # fmt: skip
        return v_means, v_quats, v_scales

    def sh_forward(self, n_bases, coeffs, means, campos):
        """Colours [C, N, 3] = max(SH(coeffs, dirs) + 0.5, 0); coeffs [N, K, 3] (all cameras) or [C, N, K, 3]."""
        C, N, K = campos.shape[0], means.shape[0], coeffs.shape[-2]
        stride = 0 if coeffs.dim() == 3 else N * K * 3
        colors = means.new_empty(C, N, 3)
        self._fn("rd_sh_forward", means.dtype)(
            C, N, K, n_bases, *self._ptrs(coeffs), stride, *self._ptrs(means, campos), torch.get_num_threads(),
            *self._ptrs(colors),
        )  # fmt: skip
        return colors

    def sh_backward(self, n_bases, coeffs, means, campos, v_colors):
        """Gradients [C, N, K, 3] of the coefficients and [C, N, 3] of the means, per camera."""
        C, N, K = campos.shape[0], means.shape[0], coeffs.shape[-2]
        stride = 0 if coeffs.dim() == 3 else N * K * 3
        v_coeffs, v_means = means.new_empty(C, N, K, 3), means.new_empty(C, N, 3)
        self._fn("rd_sh_backward", means.dtype)(
            C, N, K, n_bases, *self._ptrs(coeffs), stride, *self._ptrs(means, campos, v_colors),
            torch.get_num_threads(), *self._ptrs(v_coeffs, v_means),
        )  # fmt: skip
        return v_coeffs, v_means

    def intersect_tiles(self, means2d, half_extents, depths, tile_size, tile_width, tile_height):
        """Tile counts [tiles] and Gaussian ids [M], sorted by tile then depth (the torch `intersect_tiles` order)."""
        xy, half, z = (t.to(means2d.dtype).contiguous() for t in (means2d, half_extents, depths))
        counts = torch.empty(tile_width * tile_height, dtype=torch.int64)
        ts, tw, th = tile_size, tile_width, tile_height
        self._fn("rd_count_tiles", xy.dtype)(*self._ptrs(xy, half), len(xy), ts, tw, th, *self._ptrs(counts))
        offsets = torch.cumsum(counts, 0) - counts
        ids = torch.empty(int(counts.sum()), dtype=torch.int64)
        self._fn("rd_fill_tiles", xy.dtype)(*self._ptrs(xy, half, z), len(xy), ts, tw, th, *self._ptrs(offsets, ids))
        return counts, ids

    def ssim_forward(self, x, y, win, c1, c2):
        """Per-row sums of the SSIM map of [H, W, C] images and the map's derivatives [3, H - 10, W - 10, C]."""
        H, W, C = x.shape
        coef = x.new_empty(3, H - 10, W - 10, C)
        row_sums = x.new_empty(H - 10)
        self._fn("rd_ssim_forward", x.dtype)(
            *self._ptrs(x, y), H, W, C, *self._ptrs(win), c1, c2, torch.get_num_threads(), *self._ptrs(coef, row_sums)
        )
        return row_sums, coef

    def ssim_backward(self, x, y, win, coef, scale):
        """dL/dy [H, W, C] for L = scale * sum of the SSIM map."""
        H, W, C = x.shape
        dy = torch.empty_like(y)
        self._fn("rd_ssim_backward", x.dtype)(
            *self._ptrs(x, y), H, W, C, *self._ptrs(win, coef), scale, torch.get_num_threads(), *self._ptrs(dy)
        )
        return dy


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
