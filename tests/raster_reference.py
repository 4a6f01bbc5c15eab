"""Test-only reference compositing: `composite_tiles_autograd`, the earlier front-to-back compositing whose backward
is autograd's (moved from reliable_depth/raster_torch.py; the parity tests compare every kernel with it)."""

from __future__ import annotations

import functools
import math
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from reliable_depth.raster_torch import (
    _LOG_T_EPS,
    ALPHA_THRESHOLD,
    MAX_ALPHA,
    _block_ids,
    _tile_chunks,
    _tiles_to_image,
    footprint,
    intersect_tiles,
)


def composite_tiles_autograd(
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
    """Front-to-back alpha compositing with autograd's backward (the earlier implementation, kept as a reference).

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

    out_colors = means2d.new_zeros(n_tiles, P, D) + colors.sum() * 0.0  # graph stays connected if nothing is hit
    out_alpha = means2d.new_zeros(n_tiles, P, 1)
    # Small frames keep their intermediates for backward (fastest); large ones recompute them block by block.
    recompute = torch.is_grad_enabled() and len(gauss_ids) * P > recompute_above
    for tiles, pix, counts, starts, n_max in _tile_chunks(
        tile_counts, tile_size, width, dtype, max_chunk_elements, depth_block
    ):
        log_t = means2d.new_zeros(len(tiles), P)  # log transmittance in front of the next block
        acc_colors = means2d.new_zeros(len(tiles), P, D)
        acc_alpha = means2d.new_zeros(len(tiles), P, 1)
        active = torch.arange(len(tiles), device=device)
        for k0 in range(0, n_max, depth_block):
            # Front-to-back in depth blocks; tiles whose every pixel has terminated drop out (gsplat's early stop).
            valid, g = _block_ids(gauss_ids, counts, starts, active, k0, n_max, depth_block)  # [A, B]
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

    if background is not None:
        out_colors = out_colors + (1.0 - out_alpha) * background
    return _tiles_to_image(out_colors, width, height, tile_size), _tiles_to_image(out_alpha, width, height, tile_size)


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
