"""Gaussian rasterization with gsplat's interface: gsplat's CUDA kernels on a GPU, a tiled pure-torch path on the CPU.

`rasterization` takes and returns what `gsplat.rendering.rasterization` does for the calls Splatfacto makes
(non-packed, pinhole, RGB / RGB+ED / ED / D modes, classic or antialiased), so a model can call it unconditionally.
Tensors on a CUDA device go to gsplat; anything else goes to `rasterization_torch`, which never touches gsplat's CUDA
backend (importing it on a CPU machine with nvcc would start a JIT build).

The torch path follows gsplat 1.4.0's kernels (`rasterize_to_pixels_fwd.cu`): projection and SH from gsplat's own
torch reference (`gsplat/cuda/_torch_impl.py`), tile intersection as in `_isect_tiles`, front-to-back compositing with
alpha = min(0.999, o * exp(-sigma)), contributions below 1/255 skipped and termination when transmittance would fall
to 1e-4 or below. Gaussians are culled per 16x16 tile and only the Gaussians touching a tile are composited there;
tiles are processed in chunks of similar depth complexity so memory stays bounded.
"""

from __future__ import annotations

import functools
import math
from typing import Dict, Optional, Tuple

import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics
from torch import Tensor
from torch.utils.checkpoint import checkpoint

ALPHA_THRESHOLD = 1.0 / 255.0
MAX_ALPHA = 0.999
TRANSMITTANCE_EPS = 1e-4
_LOG_T_EPS = math.log(TRANSMITTANCE_EPS)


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

        return gsplat_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)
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

    C = viewmats.shape[0]
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    radii, means2d, depths, conics, compensations = _fully_fused_projection(
        means,
        covars,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        calc_compensations=rasterize_mode == "antialiased",
        camera_model=camera_model,  # type: ignore[arg-type]
    )
    if radius_clip > 0:
        radii = torch.where(radii.float() <= radius_clip, torch.zeros_like(radii), radii)
    opacities = opacities.repeat(C, 1)
    if compensations is not None:
        opacities = opacities * compensations

    if sh_degree is None:
        colors = colors.expand(C, -1, -1) if colors.dim() == 2 else colors
    else:
        shs = colors.expand(C, -1, -1, -1) if colors.dim() == 3 else colors
        campos = torch.inverse(viewmats)[:, None, :3, 3]
        colors = _spherical_harmonics(sh_degree, means[None] - campos, shs[..., : (sh_degree + 1) ** 2, :])
        colors = torch.clamp_min(colors + 0.5, 0.0)

    if render_mode in ("RGB+D", "RGB+ED"):
        colors = torch.cat([colors, depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        colors = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(C, 1)

    if absgrad:
        # Filled during backward by hooks in composite_tiles: sum over pixels of |dL/dmean2d|, as gsplat does.
        means2d.absgrad = torch.zeros_like(means2d)  # type: ignore[attr-defined]

    render_colors, render_alphas = [], []
    for c in range(C):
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
            absgrad_out=means2d.absgrad[c] if absgrad else None,  # type: ignore[attr-defined]
            max_chunk_elements=max_chunk_elements,
        )
        render_colors.append(rc)
        render_alphas.append(ra)
    render_colors = torch.stack(render_colors)
    render_alphas = torch.stack(render_alphas)
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )

    tile_width = math.ceil(width / tile_size)
    tile_height = math.ceil(height / tile_size)
    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opacities,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    return render_colors, render_alphas, meta


@torch.no_grad()
def intersect_tiles(
    means2d: Tensor, half_extents: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int
) -> Tuple[Tensor, Tensor]:
    """Gaussian-tile intersections of one camera, sorted by tile then depth (gsplat's `isect_tiles` order).

    Args:
        means2d: [N, 2] pixel-space means.
        half_extents: [N, 2] half width and height of each Gaussian's footprint; gsplat uses its radius for both.
            A Gaussian with a zero extent is culled.
        depths: [N] camera-space z.

    Returns:
        tile_ids [M] and gaussian_ids [M] (int64) of the M intersections.
    """
    device = means2d.device
    r = half_extents.to(means2d.dtype)
    lo = torch.floor((means2d - r) / tile_size).long()
    hi = torch.ceil((means2d + r) / tile_size).long()
    lo[:, 0].clamp_(0, tile_width)
    hi[:, 0].clamp_(0, tile_width)
    lo[:, 1].clamp_(0, tile_height)
    hi[:, 1].clamp_(0, tile_height)
    extent = (hi - lo).clamp(min=0)
    counts = extent[:, 0] * extent[:, 1] * (half_extents > 0).all(-1)
    gaussian_ids = torch.repeat_interleave(torch.arange(len(counts), device=device), counts)
    if len(gaussian_ids) == 0:
        return gaussian_ids, gaussian_ids
    # Position of each intersection inside its Gaussian's tile rectangle.
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(len(gaussian_ids), device=device) - starts[gaussian_ids]
    wx = extent[gaussian_ids, 0]
    tx = lo[gaussian_ids, 0] + local % wx
    ty = lo[gaussian_ids, 1] + local // wx
    tile_ids = ty * tile_width + tx
    depth_rank = torch.empty_like(depths, dtype=torch.long)
    depth_rank[torch.argsort(depths, stable=True)] = torch.arange(len(depths), device=device)
    order = torch.argsort(tile_ids * len(depths) + depth_rank[gaussian_ids])
    return tile_ids[order], gaussian_ids[order]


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
    recompute_above: int = 1 << 25,
) -> Tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one camera's projected Gaussians, tile by tile.

    Returns render_colors [H, W, D] and render_alphas [H, W, 1].
    """
    device, dtype = means2d.device, means2d.dtype
    D = colors.shape[-1]
    tile_width = math.ceil(width / tile_size)
    tile_height = math.ceil(height / tile_size)
    n_tiles = tile_width * tile_height
    P = tile_size * tile_size

    tile_ids, gauss_ids = intersect_tiles(
        means2d, footprint(conics, opacities, radii), depths, tile_size, tile_width, tile_height
    )
    tile_counts = torch.bincount(tile_ids, minlength=n_tiles)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts

    # Pixel centres of a tile, relative to the tile's corner.
    iy, ix = torch.meshgrid(
        torch.arange(tile_size, device=device), torch.arange(tile_size, device=device), indexing="ij"
    )
    local_xy = torch.stack([ix.reshape(-1), iy.reshape(-1)], -1).to(dtype) + 0.5  # [P, 2]

    out_colors = means2d.new_zeros(n_tiles, P, D) + colors.sum() * 0.0  # graph stays connected if nothing is hit
    out_alpha = means2d.new_zeros(n_tiles, P, 1)
    # Small frames keep their intermediates for backward (fastest); large ones recompute them block by block.
    recompute = torch.is_grad_enabled() and len(gauss_ids) * P > recompute_above
    busy = torch.nonzero(tile_counts).squeeze(-1)
    busy = busy[torch.argsort(tile_counts[busy])]  # similar counts share a chunk: little padding
    busy_counts = tile_counts[busy].tolist()
    i = 0
    while i < len(busy_counts):
        # Grow the chunk while pixels x (one depth block of) Gaussians stays under the budget.
        j = i + 1
        while j < len(busy_counts) and (j + 1 - i) * P * min(busy_counts[j], depth_block) <= max_chunk_elements:
            j += 1
        tiles = busy[i:j]
        corner = torch.stack([tiles % tile_width, tiles // tile_width], -1).to(dtype) * tile_size  # [T, 2]
        pix = corner[:, None, :] + local_xy[None]  # [T, P, 2]
        counts, starts = tile_counts[tiles], tile_starts[tiles]
        log_t = means2d.new_zeros(len(tiles), P)  # log transmittance in front of the next block
        acc_colors = means2d.new_zeros(len(tiles), P, D)
        acc_alpha = means2d.new_zeros(len(tiles), P, 1)
        active = torch.arange(len(tiles), device=device)
        for k0 in range(0, busy_counts[j - 1], depth_block):
            # Front-to-back in depth blocks; tiles whose every pixel has terminated drop out (gsplat's early stop).
            slot = k0 + torch.arange(min(depth_block, busy_counts[j - 1] - k0), device=device)
            valid = slot[None, :] < counts[active][:, None]  # [A, B]
            idx = torch.where(valid, starts[active][:, None] + slot[None, :], torch.zeros_like(slot)[None, :])
            g = torch.where(valid, gauss_ids[idx], torch.zeros_like(idx))  # [A, B]
            block = functools.partial(_composite_block, absgrad_out=absgrad_out)  # not a saved input: hooks add to it
            block_args = (means2d, conics, opacities, colors, g, valid, pix[active], log_t[active])
            if recompute:
                # Recompute the block in backward instead of keeping its [A, P, B] intermediates: memory stays
                # bounded by one block however many blocks a frame needs.
                block_colors, block_alpha, log_t_after = checkpoint(block, *block_args, use_reentrant=False)
            else:
                block_colors, block_alpha, log_t_after = block(*block_args)
            acc_colors = acc_colors.index_add(0, active, block_colors)
            acc_alpha = acc_alpha.index_add(0, active, block_alpha)
            log_t = log_t.index_put((active,), log_t_after)
            alive = (log_t_after > _LOG_T_EPS).any(-1) & (counts[active] > k0 + depth_block)
            active = active[alive]
            if len(active) == 0:
                break
        out_colors = out_colors.index_put((tiles,), acc_colors)
        out_alpha = out_alpha.index_put((tiles,), acc_alpha)
        i = j

    if background is not None:
        out_colors = out_colors + (1.0 - out_alpha) * background

    # [tiles_y, tiles_x, ty, tx, D] -> [H, W, D]
    def to_image(t: Tensor) -> Tensor:
        t = t.reshape(tile_height, tile_width, tile_size, tile_size, t.shape[-1]).permute(0, 2, 1, 3, 4)
        return t.reshape(tile_height * tile_size, tile_width * tile_size, -1)[:height, :width]

    return to_image(out_colors), to_image(out_alpha)


@torch.no_grad()
def footprint(conics: Tensor, opacities: Tensor, radii: Tensor) -> Tensor:
    """Half extents [N, 2] of the pixels a Gaussian can contribute to, within gsplat's 3-sigma radius.

    Beyond |dx| = sqrt(2 ln(255 o) Sigma_xx) every pixel has alpha < 1/255, which gsplat skips, so culling tiles
    there changes no output; it only saves work for faint and elongated Gaussians.
    """
    a, b, c = conics.unbind(-1)
    det = (a * c - b * b).clamp(min=1e-12)
    cov_diag = torch.stack([c / det, a / det], -1)
    level = torch.log((opacities.clamp(max=MAX_ALPHA) / ALPHA_THRESHOLD).clamp(min=1.0))
    half = torch.sqrt(2.0 * level[:, None] * cov_diag) * 1.001 + 0.01
    half = torch.minimum(half, radii.to(half.dtype)[:, None])
    return torch.where((radii > 0)[:, None] & (level > 0)[:, None], half, torch.zeros_like(half))


def _composite_block(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    g: Tensor,  # [A, B] Gaussian ids of a block, depth-sorted
    valid: Tensor,  # [A, B]
    pix: Tensor,  # [A, P, 2] pixel centres
    log_t: Tensor,  # [A, P] log transmittance in front of the block
    absgrad_out: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Colours [A, P, D] and alpha [A, P, 1] one depth block adds, and the log transmittance behind it."""
    delta = means2d[g][:, None, :, :] - pix[:, :, None, :]  # [A, P, B, 2], mean - pixel as in gsplat
    if absgrad_out is not None and delta.requires_grad:
        delta.register_hook(_absgrad_hook(absgrad_out, g, valid))
    conic = conics[g][:, None]  # [A, 1, B, 3]
    sigma = 0.5 * (conic[..., 0] * delta[..., 0] ** 2 + conic[..., 2] * delta[..., 1] ** 2) + (
        conic[..., 1] * delta[..., 0] * delta[..., 1]
    )
    alpha = torch.clamp_max(opacities[g][:, None, :] * torch.exp(-sigma), MAX_ALPHA)
    keep = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & valid[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    log_1ma = torch.log1p(-alpha)
    log_t_incl = log_t[..., None] + torch.cumsum(log_1ma, dim=-1)
    # A Gaussian is composited only while the transmittance after it stays above 1e-4 (gsplat's early stop).
    alive = log_t_incl > _LOG_T_EPS
    weights = torch.where(alive, alpha * torch.exp(log_t_incl - log_1ma), torch.zeros_like(alpha))
    block_colors = torch.einsum("apb,abd->apd", weights, colors[g] * valid[..., None])
    return block_colors, weights.sum(-1, keepdim=True), log_t_incl[..., -1]


def _absgrad_hook(absgrad_out: Tensor, g: Tensor, valid: Tensor):
    def hook(grad: Tensor) -> None:
        per_gauss = grad.abs().sum(dim=1) * valid[..., None]  # [T, K, 2]: sum over the tile's pixels
        absgrad_out.index_add_(0, g.reshape(-1), per_gauss.reshape(-1, 2).to(absgrad_out.dtype))

    return hook
