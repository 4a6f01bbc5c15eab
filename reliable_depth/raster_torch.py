"""The pure-torch compositing path of the CPU rasterizer (`reliable_depth.rasterizer`): gsplat's compositing rules
(alpha threshold, alpha cap, transmittance cut-off, footprints), the tile-vectorised torch kernel with its analytic
backward (the fallback where no compiled kernel loads, and the kernel of float64 parity runs), and the tile
intersections (`intersect_tiles`) both paths use. The autograd-through reference `composite_tiles_autograd` that the
parity tests compare every kernel with lives in tests/raster_reference.py. Split from rasterizer.py, which imports
this module (never the reverse) and re-exports these names."""

from __future__ import annotations

import math
from typing import List, Tuple

import torch
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0
MAX_ALPHA = 0.999
TRANSMITTANCE_EPS = 1e-4
_LOG_T_EPS = math.log(TRANSMITTANCE_EPS)


def pixel_extents(conics: Tensor, opacities: Tensor, radii: Tensor) -> Tensor:
    """Half extents [N, 2] beyond which a Gaussian's alpha is below 1/255 (`footprint` before its radius clip).

    Inside a tile the compiled kernel visits only these pixels of a Gaussian: the others are skipped by the rules.
    Not clipped to gsplat's radius, which only decides the tiles: within a tile gsplat evaluates every pixel.
    """
    return footprint(conics, opacities, radii, clip_to_radius=False)


class _TorchComposite(torch.autograd.Function):
    """The pure-torch kernel: vectorised over tiles x pixels x a depth block, with the same analytic backward.

    Forward runs without autograd and keeps, per depth block, only the block's Gaussian ids and the log
    transmittance in front of it; backward visits the blocks back to front, recomputes their alphas and carries the
    colour behind each pixel (gsplat's `buffer`), so its memory is one block's, like the forward's.
    """

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, geometry, max_chunk_elements, depth_block):
        width, height, tile_size, tile_counts, gauss_ids, absgrad_out = geometry
        means2d, conics, colors, opacities = (t.detach() for t in (means2d, conics, colors, opacities))
        out_colors, out_alpha, log_t_final, chunks = _torch_composite_forward(
            means2d, conics, colors, opacities, tile_counts, gauss_ids, tile_size, width, max_chunk_elements,
            depth_block,
        )  # fmt: skip
        ctx.save_for_backward(means2d, conics, colors, opacities, log_t_final)
        ctx.chunks = chunks
        ctx.geometry = (width, height, tile_size, absgrad_out)
        return _tiles_to_image(out_colors, width, height, tile_size), _tiles_to_image(
            out_alpha, width, height, tile_size
        )

    @staticmethod
    def backward(ctx, v_colors, v_alpha):
        means2d, conics, colors, opacities, log_t_final = ctx.saved_tensors
        width, height, tile_size, absgrad_out = ctx.geometry
        v_colors = _image_to_tiles(v_colors.to(colors.dtype), tile_size)
        v_alpha = _image_to_tiles(v_alpha.to(colors.dtype), tile_size)[..., 0]
        grads = [torch.zeros_like(t) for t in (means2d, conics, colors, opacities)]
        v_abs = torch.zeros_like(means2d) if absgrad_out is not None else None
        for tiles, pix, blocks in ctx.chunks:
            gc_tiles, ga_tiles, t_final = v_colors[tiles], v_alpha[tiles], torch.exp(log_t_final[tiles])
            behind = torch.zeros_like(ga_tiles)  # sum over the Gaussians behind of w_j (c_j . dL/dC), per pixel
            for active, g, valid, log_t in reversed(blocks):
                behind[active] = _torch_block_backward(
                    means2d, conics, colors, opacities, g, valid, pix[active], log_t, gc_tiles[active],
                    ga_tiles[active], t_final[active], behind[active], grads, v_abs,
                )  # fmt: skip
        if v_abs is not None:
            absgrad_out.add_(v_abs.to(absgrad_out.dtype))
        return (*grads, None, None, None)


def _image_to_tiles(t: Tensor, tile_size: int) -> Tensor:
    """[H, W, D] -> [tiles_y * tiles_x, tile_size * tile_size, D], zero padded."""
    H, W, D = t.shape
    th, tw = math.ceil(H / tile_size), math.ceil(W / tile_size)
    t = torch.nn.functional.pad(t, (0, 0, 0, tw * tile_size - W, 0, th * tile_size - H))
    t = t.reshape(th, tile_size, tw, tile_size, D).permute(0, 2, 1, 3, 4)
    return t.reshape(th * tw, tile_size * tile_size, D)


def _tiles_to_image(t: Tensor, width: int, height: int, tile_size: int) -> Tensor:
    """[tiles_y * tiles_x, tile_size * tile_size, D] -> [H, W, D]."""
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    t = t.reshape(th, tw, tile_size, tile_size, t.shape[-1]).permute(0, 2, 1, 3, 4)
    return t.reshape(th * tile_size, tw * tile_size, -1)[:height, :width]


def _block_alphas(means2d, conics, opacities, g, valid, pix, log_t):
    """One depth block's per-pair quantities [A, P, B] (tests/raster_reference.py's `_composite_block` arithmetic)."""
    mean = means2d[g]  # [A, B, 2]
    dx = mean[:, None, :, 0] - pix[:, :, None, 0]  # [A, P, B], mean - pixel as in gsplat
    dy = mean[:, None, :, 1] - pix[:, :, None, 1]
    conic = conics[g][:, None]  # [A, 1, B, 3]
    sigma = 0.5 * (conic[..., 0] * dx * dx + conic[..., 2] * dy * dy) + conic[..., 1] * dx * dy
    vis = torch.exp(-sigma)
    raw = opacities[g][:, None, :] * vis
    alpha = torch.clamp_max(raw, MAX_ALPHA)
    keep = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & valid[:, None, :]
    alpha = torch.where(keep, alpha, 0.0)
    log_1ma = torch.log1p(-alpha)
    log_t_incl = log_t[..., None] + torch.cumsum(log_1ma, dim=-1)
    # A Gaussian is composited only while the transmittance after it stays above 1e-4 (gsplat's early stop).
    alive = log_t_incl > _LOG_T_EPS
    T = torch.exp(log_t_incl - log_1ma)
    weights = torch.where(alive, alpha * T, 0.0)
    return dx, dy, conic, vis, raw, alpha, keep, alive, log_1ma, log_t_incl, T, weights


def _tile_chunks(tile_counts, tile_size, width, dtype, max_chunk_elements, depth_block):
    """Busy tiles in chunks of similar Gaussian counts (little padding), each grown while pixels x (one depth block
    of) Gaussians stays under the budget: (tiles, pixel centres [T, P, 2], counts, starts, largest count)."""
    device, P = tile_counts.device, tile_size * tile_size
    tile_width = math.ceil(width / tile_size)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts
    iy, ix = torch.meshgrid(
        torch.arange(tile_size, device=device), torch.arange(tile_size, device=device), indexing="ij"
    )
    local_xy = torch.stack([ix.reshape(-1), iy.reshape(-1)], -1).to(dtype) + 0.5  # pixel centres from the corner
    busy = torch.nonzero(tile_counts).squeeze(-1)
    busy = busy[torch.argsort(tile_counts[busy])]
    busy_counts = tile_counts[busy].tolist()
    i = 0
    while i < len(busy_counts):
        j = i + 1
        while j < len(busy_counts) and (j + 1 - i) * P * min(busy_counts[j], depth_block) <= max_chunk_elements:
            j += 1
        tiles = busy[i:j]
        corner = torch.stack([tiles % tile_width, tiles // tile_width], -1).to(dtype) * tile_size  # [T, 2]
        yield tiles, corner[:, None, :] + local_xy[None], tile_counts[tiles], tile_starts[tiles], busy_counts[j - 1]
        i = j


def _block_ids(gauss_ids, counts, starts, active, k0, n_max, depth_block):
    """The active tiles' Gaussians k0 .. k0 + depth_block in depth order: (valid [A, B], ids [A, B]: 0 if invalid)."""
    slot = k0 + torch.arange(min(depth_block, n_max - k0), device=gauss_ids.device)
    valid = slot[None, :] < counts[active][:, None]
    idx = torch.where(valid, starts[active][:, None] + slot[None, :], torch.zeros_like(slot)[None, :])
    return valid, torch.where(valid, gauss_ids[idx], torch.zeros_like(idx))


@torch.no_grad()
def _torch_composite_forward(
    means2d, conics, colors, opacities, tile_counts, gauss_ids, tile_size, width, max_chunk_elements, depth_block
):
    """Colours [n_tiles, P, D], alpha [n_tiles, P, 1], final log transmittance [n_tiles, P] and the saved blocks."""
    device, dtype = means2d.device, means2d.dtype
    D, P, n_tiles = colors.shape[-1], tile_size * tile_size, len(tile_counts)
    out_colors = means2d.new_zeros(n_tiles, P, D)
    out_alpha = means2d.new_zeros(n_tiles, P, 1)
    log_t_final = means2d.new_zeros(n_tiles, P)  # over the composited Gaussians only: gsplat's T_final
    chunks: List[Tuple[Tensor, Tensor, list]] = []
    for tiles, pix, counts, starts, n_max in _tile_chunks(
        tile_counts, tile_size, width, dtype, max_chunk_elements, depth_block
    ):
        log_t = means2d.new_zeros(len(tiles), P)  # log transmittance in front of the next block (all Gaussians)
        log_t_used = means2d.new_zeros(len(tiles), P)  # ... of the composited ones
        acc_colors = means2d.new_zeros(len(tiles), P, D)
        acc_alpha = means2d.new_zeros(len(tiles), P, 1)
        active = torch.arange(len(tiles), device=device)
        blocks = []
        for k0 in range(0, n_max, depth_block):
            # Front-to-back in depth blocks; tiles whose every pixel has terminated drop out (gsplat's early stop).
            valid, g = _block_ids(gauss_ids, counts, starts, active, k0, n_max, depth_block)  # [A, B]
            blocks.append((active, g, valid, log_t[active]))
            *_, alive, log_1ma, log_t_incl, _, weights = _block_alphas(
                means2d, conics, opacities, g, valid, pix[active], log_t[active]
            )
            acc_colors[active] += torch.einsum("apb,abd->apd", weights, colors[g] * valid[..., None])
            acc_alpha[active] += weights.sum(-1, keepdim=True)
            log_t_used[active] += torch.where(alive, log_1ma, torch.zeros_like(log_1ma)).sum(-1)
            log_t[active] = log_t_incl[..., -1]
            still = (log_t_incl[..., -1] > _LOG_T_EPS).any(-1) & (counts[active] > k0 + depth_block)
            active = active[still]
            if len(active) == 0:
                break
        out_colors[tiles] = acc_colors
        out_alpha[tiles] = acc_alpha
        log_t_final[tiles] = log_t_used
        chunks.append((tiles, pix, blocks))
    return out_colors, out_alpha, log_t_final, chunks


@torch.no_grad()
def _torch_block_backward(
    means2d, conics, colors, opacities, g, valid, pix, log_t, v_c, v_a, t_final, behind, grads, v_abs
) -> Tensor:
    """Add one depth block's gradients to `grads` (and `v_abs` unless None); returns `behind` including this block.

    dL/dalpha_k = T_k (c_k . v_C) - (behind_k - T_final v_A) / (1 - alpha_k), behind_k = sum_{j > k} w_j (c_j . v_C),
    as in gsplat's backward (where the background term is folded into v_A by the caller's autograd).
    """
    dx, dy, conic, vis, raw, alpha, keep, alive, _, _, T, weights = _block_alphas(
        means2d, conics, opacities, g, valid, pix, log_t
    )
    col = colors[g] * valid[..., None]  # [A, B, D]
    c_dot = torch.einsum("abd,apd->apb", col, v_c)  # c_k . dL/dC per pair
    w_dot = weights * c_dot
    # Exclusive suffix sum within the block, plus everything behind the block.
    suffix = (behind + w_dot.sum(-1))[..., None] - torch.cumsum(w_dot, -1)
    v_alpha = T * c_dot - (suffix - (t_final * v_a)[..., None]) / (1.0 - alpha)
    use = alive & keep & (raw <= MAX_ALPHA)
    v_sigma = torch.where(use, -raw * v_alpha, 0.0)  # [A, P, B]
    vs_dx, vs_dy = v_sigma * dx, v_sigma * dy
    # The conic is constant over a tile's pixels: sum the pixel terms first.
    s_dx, s_dy = vs_dx.sum(1), vs_dy.sum(1)  # [A, B]
    ca, cb, cc = conics[g].unbind(-1)
    v_xy = torch.stack([ca * s_dx + cb * s_dy, cb * s_dx + cc * s_dy], -1)
    v_conic = torch.stack([0.5 * (vs_dx * dx).sum(1), (vs_dx * dy).sum(1), 0.5 * (vs_dy * dy).sum(1)], -1)
    v_col = torch.einsum("apb,apd->abd", weights, v_c)
    v_op = torch.where(use, vis * v_alpha, 0.0).sum(1)
    flat = g.reshape(-1)
    grads[0].index_add_(0, flat, v_xy.reshape(-1, 2))
    grads[1].index_add_(0, flat, v_conic.reshape(-1, 3))
    grads[2].index_add_(0, flat, v_col.reshape(-1, col.shape[-1]))
    grads[3].index_add_(0, flat, v_op.reshape(-1))
    if v_abs is not None:
        ca, cb, cc = (t[:, None] for t in (ca, cb, cc))
        abs_xy = torch.stack([(ca * vs_dx + cb * vs_dy).abs().sum(1), (cb * vs_dx + cc * vs_dy).abs().sum(1)], -1)
        v_abs.index_add_(0, flat, abs_xy.reshape(-1, 2))
    return behind + w_dot.sum(-1)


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


@torch.no_grad()
def footprint(conics: Tensor, opacities: Tensor, radii: Tensor, clip_to_radius: bool = True) -> Tensor:
    """Half extents [N, 2] of the pixels a Gaussian can contribute to, within gsplat's 3-sigma radius.

    Beyond |dx| = sqrt(2 ln(255 o) Sigma_xx) every pixel has alpha < 1/255, which gsplat skips, so culling tiles
    there changes no output; it only saves work for faint and elongated Gaussians. `clip_to_radius=False` leaves
    out the clip to gsplat's radius (see `pixel_extents`).
    """
    a, b, c = conics.unbind(-1)
    det = (a * c - b * b).clamp(min=1e-12)
    cov_diag = torch.stack([c / det, a / det], -1)
    level = torch.log((opacities.clamp(max=MAX_ALPHA) / ALPHA_THRESHOLD).clamp(min=1.0))
    half = torch.sqrt(2.0 * level[:, None] * cov_diag) * 1.001 + 0.01
    if clip_to_radius:
        half = torch.minimum(half, radii.to(half.dtype)[:, None])
    return torch.where((radii > 0)[:, None] & (level > 0)[:, None], half, torch.zeros_like(half))
