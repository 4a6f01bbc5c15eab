"""Gaussian rasterization with gsplat's interface: gsplat's CUDA kernels on a GPU, a tiled CPU path otherwise.

`rasterization` takes and returns what `gsplat.rendering.rasterization` does for the calls Splatfacto makes
(non-packed, pinhole, RGB / RGB+ED / ED / D modes, classic or antialiased), so a model can call it unconditionally.
Tensors on a CUDA device go to gsplat; anything else goes to `rasterization_torch`, which never touches gsplat's CUDA
backend (importing it on a CPU machine with nvcc would start a JIT build).

Upstream this mirrors (gsplat 1.4.0, Apache-2.0):
- `gsplat/rendering.py::_rasterization` (the torch reference pipeline): `rasterization_torch` makes the same steps
  (covariances, projection, SH colours clamped at -0.5, depth appended as an extra channel, ED = D / alpha).
- `gsplat/cuda/_torch_impl.py`: `_quat_scale_to_covar_preci`, `_fully_fused_projection` and `_spherical_harmonics`
  are called as they are (through `reliable_depth.compat.gsplat_torch_impl`) on the torch path; with the compiled
  kernels, `_raster_kernels/project.cpp` computes the same (forward and analytic vjp, autograd `Project` and
  `SHColors`). `intersect_tiles` reproduces `_isect_tiles`' intersections and order (compiled: a counting sort).
- `gsplat/cuda/csrc/rasterize_to_pixels_fwd.cu` / `rasterize_to_pixels_bwd.cu`: the compositing rules (alpha =
  min(0.999, o * exp(-sigma)), contributions with sigma < 0 or alpha < 1/255 skipped, a pixel stops when its
  transmittance would fall to 1e-4 or below) and the analytic backward (final transmittance and last contributing
  Gaussian saved per pixel, then a back-to-front walk), in `_raster_kernels/composite.cpp` and `_TorchComposite`.

Compositing (`composite_tiles`) is a `torch.autograd.Function` with that analytic backward, so no per-pair autograd
graph is kept. Two kernels implement it: a compiled C++ one (`reliable_depth/_raster_kernels`, built on first use
with the system compiler in a few seconds and cached; torch's threads take 16x16 tiles and visit only the pixels
of each Gaussian's footprint, float32 eight pixels at a time with AVX2) and a pure-torch one (the fallback without
a compiler, and the reference: tiles in chunks of similar depth complexity, Gaussians in depth blocks, so memory
stays bounded). `composite_tiles_autograd` (tests/raster_reference.py) is the
earlier compositing whose backward is autograd's, kept by the tests as a second reference.
`RELIABLE_DEPTH_RASTER_KERNEL=torch|cpp` forces a kernel (torch: projection and SH on gsplat's torch pieces too).
"""

from __future__ import annotations

import collections
import math
import os
import sys
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from reliable_depth._raster_kernels.autograd import Project, SHColors
from reliable_depth.compat import gsplat_torch_impl

# The compositing rules and the torch path live in raster_torch; re-exported here, where callers and tests find them.
from reliable_depth.raster_torch import (  # noqa: F401
    _LOG_T_EPS,
    ALPHA_THRESHOLD,
    MAX_ALPHA,
    TRANSMITTANCE_EPS,
    _TorchComposite,
    footprint,
    intersect_tiles,
    pixel_extents,
)

_fully_fused_projection = gsplat_torch_impl("_fully_fused_projection")
_quat_scale_to_covar_preci = gsplat_torch_impl("_quat_scale_to_covar_preci")
_spherical_harmonics = gsplat_torch_impl("_spherical_harmonics")

BACKEND_CALLS: collections.Counter = collections.Counter()
"""Calls of `rasterization` per backend ("gsplat" on CUDA tensors, "torch" otherwise), for benchmarks and tests."""


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    **kwargs,
) -> Tuple[Tensor, Tensor, Dict]:
    """Render Gaussians with gsplat's CUDA kernels on a GPU, else with `rasterization_torch`.

    Same arguments and outputs as `gsplat.rendering.rasterization`.
    """
    if means.is_cuda:
        from gsplat.rendering import rasterization as gsplat_rasterization

        BACKEND_CALLS["gsplat"] += 1
        return gsplat_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)
    BACKEND_CALLS["torch"] += 1
    return rasterization_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)


def rasterization_torch(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D], [C, N, D] or SH [N, K, 3], [C, N, K, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    camera_model: str = "pinhole",
    max_chunk_elements: int = 1 << 22,
    **unsupported,
) -> Tuple[Tensor, Tensor, Dict]:
    """Pure-torch rasterization with the outputs of `gsplat.rendering.rasterization(packed=False)`.

    Returns `(render_colors [C, H, W, D'], render_alphas [C, H, W, 1], meta)`, where meta holds what gsplat's
    DefaultStrategy reads (`means2d` with `.absgrad` after backward when `absgrad=True`, `radii`, `width`,
    `height`, `n_cameras`, `gaussian_ids=None`, ...). `max_chunk_elements` bounds pixels x Gaussians per chunk.
    """
    _check_supported(packed, sparse_grad, render_mode, rasterize_mode, unsupported)
    C = viewmats.shape[0]
    module = _compiled_module(means, quats, scales, viewmats, Ks, colors, camera_model, sh_degree)
    radii, means2d, depths, conics, compensations = _project(
        means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
        rasterize_mode == "antialiased", camera_model, module,
    )  # fmt: skip
    if radius_clip > 0:
        radii = torch.where(radii.float() <= radius_clip, torch.zeros_like(radii), radii)
    opacities = opacities.repeat(C, 1)
    if compensations is not None:
        opacities = opacities * compensations
    colors = _view_colors(colors, sh_degree, means, viewmats, module)
    colors, backgrounds = _with_depth_channel(colors, depths, backgrounds, render_mode, C)

    if absgrad:
        # Filled during composite_tiles' backward: sum over pixels of |dL/dmean2d|, as gsplat does.
        means2d.absgrad = torch.zeros_like(means2d)  # type: ignore[attr-defined]

    render_colors, render_alphas = _composite_cameras(
        means2d, conics, colors, opacities, radii, depths, width, height, tile_size, backgrounds,
        means2d.absgrad if absgrad else None, max_chunk_elements,  # type: ignore[attr-defined]
    )  # fmt: skip
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )
    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opacities,
        "tile_width": math.ceil(width / tile_size),
        "tile_height": math.ceil(height / tile_size),
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    return render_colors, render_alphas, meta


def _check_supported(packed, sparse_grad, render_mode, rasterize_mode, unsupported) -> None:
    """Refuse what rasterization_torch does not implement, before any work, instead of rendering something else."""
    if packed:
        raise NotImplementedError("rasterization_torch implements packed=False only (what Splatfacto uses).")
    if sparse_grad:
        raise NotImplementedError("rasterization_torch has no sparse gradients.")
    for name, value in unsupported.items():
        if name == "distributed" and value:
            raise NotImplementedError("rasterization_torch does not support distributed rendering.")
        if name == "covars" and value is not None:
            raise NotImplementedError("rasterization_torch takes quats and scales, not covars.")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"Unknown render_mode {render_mode!r}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"Unknown rasterize_mode {rasterize_mode!r}")


def _project(
    means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, antialiased, camera_model, module
):
    """Radii, 2D means, depths, conics and compensations per camera: the compiled kernel when `module` covers the
    call, else gsplat's torch reference (covariances, then the fully fused projection)."""
    if module is not None:
        return Project.apply(
            means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, antialiased, module
        )
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    return _fully_fused_projection(
        means,
        covars,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        calc_compensations=antialiased,
        camera_model=camera_model,  # type: ignore[arg-type]
    )


def _view_colors(colors: Tensor, sh_degree: Optional[int], means: Tensor, viewmats: Tensor, module) -> Tensor:
    """Colours per camera [C, N, D]: given ones broadcast, or SH evaluated towards each camera (clamped at -0.5 as
    gsplat does)."""
    C = viewmats.shape[0]
    if sh_degree is None:
        return colors.expand(C, -1, -1) if colors.dim() == 2 else colors
    if module is not None:
        campos = torch.inverse(viewmats.detach())[:, :3, 3].to(means.dtype)
        return SHColors.apply((sh_degree + 1) ** 2, colors, means, campos, module)
    shs = colors.expand(C, -1, -1, -1) if colors.dim() == 3 else colors
    campos = torch.inverse(viewmats)[:, None, :3, 3]
    colors = _spherical_harmonics(sh_degree, means[None] - campos, shs[..., : (sh_degree + 1) ** 2, :])
    return torch.clamp_min(colors + 0.5, 0.0)


def _with_depth_channel(
    colors: Tensor, depths: Tensor, backgrounds: Optional[Tensor], render_mode: str, C: int
) -> Tuple[Tensor, Optional[Tensor]]:
    """Colours and backgrounds as the render mode composites them: depth appended as a channel (its background 0),
    or depth alone."""
    if render_mode in ("RGB+D", "RGB+ED"):
        colors = torch.cat([colors, depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        colors = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(C, 1)
    return colors, backgrounds


def _composite_cameras(
    means2d,
    conics,
    colors,
    opacities,
    radii,
    depths,
    width,
    height,
    tile_size,
    backgrounds,
    absgrad,
    max_chunk_elements,
) -> Tuple[Tensor, Tensor]:
    """Colours [C, H, W, D] and alphas [C, H, W, 1], one camera at a time: composite_tiles works on one image."""
    render_colors, render_alphas = [], []
    for c in range(means2d.shape[0]):
        rc, ra = composite_tiles(
            means2d[c],
            conics[c],
            colors[c],
            opacities[c],
            radii[c],
            depths[c],
            width,
            height,
            tile_size,
            background=None if backgrounds is None else backgrounds[c],
            absgrad_out=None if absgrad is None else absgrad[c],
            max_chunk_elements=max_chunk_elements,
        )
        render_colors.append(rc)
        render_alphas.append(ra)
    return torch.stack(render_colors), torch.stack(render_alphas)


def _compiled_module(means, quats, scales, viewmats, Ks, colors, camera_model, sh_degree):
    """The compiled kernels when they cover this call (pinhole, float32/64, SH degree <= 3, no camera gradient),
    else None: projection and SH then run on gsplat's torch reference pieces."""
    if camera_model != "pinhole" or composite_kernel() != "cpp":
        return None
    if means.dtype not in (torch.float32, torch.float64) or any(t.dtype != means.dtype for t in (quats, scales)):
        return None
    if torch.is_grad_enabled() and (viewmats.requires_grad or Ks.requires_grad):
        return None
    if sh_degree is not None and (sh_degree > 3 or colors.shape[-1] != 3 or colors.dim() not in (3, 4)):
        return None
    from reliable_depth._raster_kernels import load_composite_kernel

    return load_composite_kernel()


_KERNEL_ANNOUNCED = False


def composite_kernel() -> str:
    """The compositing kernel that runs here: "cpp" when the compiled kernel builds or loads, else "torch".

    `RELIABLE_DEPTH_RASTER_KERNEL=torch` forces the pure-torch kernel; `=cpp` makes a failed build an error.
    The first call prints one line saying which kernel runs (and why the compiled one does not, if it does not).
    """
    global _KERNEL_ANNOUNCED
    forced = os.environ.get("RELIABLE_DEPTH_RASTER_KERNEL", "").strip().lower()
    if forced not in ("", "torch", "cpp"):
        raise ValueError(f"RELIABLE_DEPTH_RASTER_KERNEL={forced!r}: expected 'torch' or 'cpp'")
    if forced == "torch":
        kernel, why = "torch", "RELIABLE_DEPTH_RASTER_KERNEL=torch"
    else:
        from reliable_depth import _raster_kernels

        kernel = "cpp" if _raster_kernels.load_composite_kernel() is not None else "torch"
        why = _raster_kernels.LOAD_ERROR
        if forced == "cpp" and kernel != "cpp":
            raise RuntimeError(f"RELIABLE_DEPTH_RASTER_KERNEL=cpp but the C++ compositing kernel is unavailable: {why}")
    if not _KERNEL_ANNOUNCED:
        _KERNEL_ANNOUNCED = True
        detail = "compiled C++ kernel" if kernel == "cpp" else f"pure-torch kernel ({why})"
        print(f"reliable_depth.rasterizer: CPU compositing with the {detail}", file=sys.stderr)
    return kernel


def composite_tiles(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    colors: Tensor,  # [N, D]
    opacities: Tensor,  # [N]
    radii: Tensor,  # [N]
    depths: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = 16,
    background: Optional[Tensor] = None,  # [D]
    absgrad_out: Optional[Tensor] = None,  # [N, 2], accumulated during backward
    max_chunk_elements: int = 1 << 22,
    depth_block: int = 64,
    kernel: Optional[str] = None,
) -> Tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one camera's projected Gaussians, tile by tile, with an analytic backward.

    Returns render_colors [H, W, D] and render_alphas [H, W, 1]. Gradients reach means2d, conics, colors, opacities
    (and background through autograd); `absgrad_out` receives the sum over pixels of |dL/dmeans2d| per Gaussian, as
    gsplat's `absgrad`. `kernel` is "cpp" or "torch" (default: `composite_kernel()`); `max_chunk_elements` (pixels x
    Gaussians per chunk) and `depth_block` only shape the torch kernel's work.
    """
    kernel = kernel or composite_kernel()
    if kernel not in ("cpp", "torch"):
        raise ValueError(f"Unknown compositing kernel {kernel!r} (expected 'cpp' or 'torch')")
    tile_width = math.ceil(width / tile_size)
    tile_height = math.ceil(height / tile_size)
    module = None
    if kernel == "cpp":
        from reliable_depth._raster_kernels import load_composite_kernel

        module = load_composite_kernel()
        if module is None:
            raise RuntimeError("composite_tiles(kernel='cpp'): the C++ compositing kernel is unavailable")
    with torch.no_grad():
        half = footprint(conics, opacities, radii)
        if module is not None:  # the same intersections and order, by a counting sort
            tile_counts, gauss_ids = module.intersect_tiles(means2d, half, depths, tile_size, tile_width, tile_height)
        else:
            tile_ids, gauss_ids = intersect_tiles(means2d, half, depths, tile_size, tile_width, tile_height)
            tile_counts = torch.bincount(tile_ids, minlength=tile_width * tile_height)
    geometry = (width, height, tile_size, tile_counts, gauss_ids, absgrad_out)
    if kernel == "cpp":
        extents = pixel_extents(conics.detach(), opacities.detach(), radii)
        out_colors, out_alpha = _CppComposite.apply(means2d, conics, colors, opacities, extents, geometry, module)
    else:
        out_colors, out_alpha = _TorchComposite.apply(
            means2d, conics, colors, opacities, geometry, max_chunk_elements, depth_block
        )
    if background is not None:
        out_colors = out_colors + (1.0 - out_alpha) * background
    return out_colors, out_alpha


@torch.no_grad()
def _accumulate(
    per_isect: Tensor, gauss_ids: Tensor, n: int, d: int, absgrad_out: Optional[Tensor]
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-intersection gradients [M, 8 + D] (xy, conic, colour, opacity, |xy|) summed per Gaussian."""
    total = per_isect.new_zeros(n, per_isect.shape[1]).index_add_(0, gauss_ids, per_isect)
    if absgrad_out is not None:
        absgrad_out.add_(total[:, 6 + d : 8 + d].to(absgrad_out.dtype))
    return total[:, :2], total[:, 2:5], total[:, 5 : 5 + d], total[:, 5 + d]


def _busiest_first(tile_counts: Tensor) -> Tensor:
    """The tiles with Gaussians, most intersections first: the kernel's threads take them one at a time in this
    order, so the longest tiles start early and the threads finish together."""
    busy = torch.nonzero(tile_counts).squeeze(-1)
    return busy[torch.argsort(tile_counts[busy], descending=True, stable=True)].contiguous()


class _CppComposite(torch.autograd.Function):
    """The compiled kernel: forward saves T_final and last ids per pixel; backward is gsplat's reverse walk."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, extents, geometry, module):
        width, height, tile_size, tile_counts, gauss_ids, absgrad_out = geometry
        offsets = torch.cat([tile_counts.new_zeros(1), torch.cumsum(tile_counts, 0)])
        order = _busiest_first(tile_counts)
        dtype = means2d.dtype
        inputs = [t.detach().to(dtype).contiguous() for t in (means2d, conics, colors, opacities, extents)]
        out_colors, T_final, last_ids, reach = module.forward(
            *inputs, offsets.contiguous(), gauss_ids.contiguous(), order, width, height, tile_size
        )
        ctx.save_for_backward(*inputs, offsets, gauss_ids, order, T_final, last_ids, reach)
        ctx.geometry = (width, height, tile_size, absgrad_out, module)
        return out_colors, (1.0 - T_final)[..., None]

    @staticmethod
    def backward(ctx, v_colors, v_alpha):
        means2d, conics, colors, opacities, extents, offsets, gauss_ids, order, T_final, last_ids, reach = (
            ctx.saved_tensors
        )
        width, height, tile_size, absgrad_out, module = ctx.geometry
        per_isect = module.backward(
            means2d, conics, colors, opacities, extents, offsets, gauss_ids, order, width, height, tile_size,
            T_final, last_ids, reach, v_colors.to(colors.dtype).contiguous(),
            v_alpha[..., 0].to(colors.dtype).contiguous(),
        )  # fmt: skip
        v_xy, v_conic, v_col, v_op = _accumulate(per_isect, gauss_ids, len(means2d), colors.shape[1], absgrad_out)
        return v_xy, v_conic, v_col, v_op, None, None, None
