"""The torch rasterizer against gsplat's own torch reference pieces and a per-pixel reference of gsplat's kernel."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _isect_tiles, _quat_scale_to_covar_preci

from reliable_depth.rasterizer import (
    ALPHA_THRESHOLD,
    MAX_ALPHA,
    TRANSMITTANCE_EPS,
    composite_tiles,
    intersect_tiles,
    rasterization,
    rasterization_torch,
)


def random_scene(n: int, width: int, height: int, seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.5, 0.6, 1.0], dtype=dtype)
    means[:, 2] += 5.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.25 + 0.01
    opacities = torch.rand(n, generator=g, dtype=dtype) * 0.95 + 0.02
    sh = torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.4
    viewmats = torch.eye(4, dtype=dtype)[None]
    f = 0.9 * width
    Ks = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]], dtype=dtype)
    return means, quats, scales, opacities, sh, viewmats, Ks


def reference_composite(means2d, conics, colors, opacities, radii, depths, width, height, background=None):
    """Every pixel against every Gaussian in depth order, with the rules of gsplat's rasterize_to_pixels kernel."""
    order = torch.argsort(depths)
    order = order[radii[order] > 0]
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px = xs.reshape(-1).to(means2d.dtype) + 0.5
    py = ys.reshape(-1).to(means2d.dtype) + 0.5
    T = torch.ones_like(px)
    done = torch.zeros_like(px, dtype=torch.bool)
    out = torch.zeros(len(px), colors.shape[-1], dtype=means2d.dtype)
    for gid in order.tolist():
        dx, dy = means2d[gid, 0] - px, means2d[gid, 1] - py
        a, b, c = conics[gid]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(opacities[gid] * torch.exp(-sigma), max=MAX_ALPHA)
        use = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & ~done
        next_T = T * (1 - alpha)
        stop = use & (next_T <= TRANSMITTANCE_EPS)
        done = done | stop
        use = use & ~stop
        w = torch.where(use, alpha * T, torch.zeros_like(alpha))
        out = out + w[:, None] * colors[gid]
        T = torch.where(use, next_T, T)
    alpha_img = (1 - T).reshape(height, width, 1)
    out = out.reshape(height, width, -1)
    if background is not None:
        out = out + T.reshape(height, width, 1) * background
    return out, alpha_img


def project(means, quats, scales, viewmats, Ks, width, height):
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False, triu=False)
    return _fully_fused_projection(means, covars, viewmats, Ks, width, height)


def test_tile_intersections_match_gsplat_reference():
    W, H = 70, 45
    means, quats, scales, _, _, viewmats, Ks = random_scene(60, W, H, dtype=torch.float32)
    radii, means2d, depths, _, _ = project(means, quats, scales, viewmats, Ks, W, H)
    tw, th = math.ceil(W / 16), math.ceil(H / 16)
    _, isect_ids, flatten_ids = _isect_tiles(means2d, radii, depths, 16, tw, th)
    tiles, gids = intersect_tiles(means2d[0], radii[0, :, None].expand(-1, 2), depths[0], 16, tw, th)
    assert len(tiles) == len(isect_ids) > 0
    assert torch.equal(tiles, (isect_ids >> 32).long())
    assert torch.equal(gids, flatten_ids.long())


@pytest.mark.parametrize("width,height,n", [(40, 30, 80), (67, 33, 150)])
def test_compositing_matches_per_pixel_reference(width, height, n):
    means, quats, scales, opacities, sh, viewmats, Ks = random_scene(n, width, height, seed=n)
    radii, means2d, depths, conics, _ = project(means, quats, scales, viewmats, Ks, width, height)
    colors = torch.rand(n, 4, dtype=means.dtype)
    bg = torch.tensor([0.2, 0.5, 0.7, 0.0], dtype=means.dtype)
    args = (means2d[0], conics[0], colors, opacities, radii[0], depths[0], width, height)
    ref_c, ref_a = reference_composite(*args, background=bg)
    # A small depth block and chunk budget exercise block-wise early termination and multi-chunk tiling.
    out_c, out_a = composite_tiles(*args, background=bg, depth_block=7, max_chunk_elements=2000)
    assert ref_a.max() > 0.9  # the scene is dense enough that termination actually happens
    assert torch.allclose(out_c, ref_c, atol=1e-10)
    assert torch.allclose(out_a, ref_a, atol=1e-10)


@pytest.mark.parametrize("recompute_above", [0, 1 << 40], ids=["recomputed-blocks", "kept-intermediates"])
def test_gradients_match_reference(recompute_above):
    W, H, n = 36, 28, 60
    means, quats, scales, opacities, _, viewmats, Ks = random_scene(n, W, H, seed=3)
    radii, means2d, depths, conics, _ = project(means, quats, scales, viewmats, Ks, W, H)
    colors = torch.rand(n, 3, dtype=means.dtype)
    grads = []
    for fn in (reference_composite, functools.partial(composite_tiles, recompute_above=recompute_above)):
        m2d = means2d[0].detach().requires_grad_()
        con = conics[0].detach().requires_grad_()
        col = colors.clone().requires_grad_()
        op = opacities.clone().requires_grad_()
        c, a = fn(m2d, con, col, op, radii[0], depths[0], W, H)
        weights = torch.linspace(0, 1, c.numel(), dtype=c.dtype).reshape(c.shape)
        ((c * weights).sum() + a.sum()).backward()
        grads.append([m2d.grad, con.grad, col.grad, op.grad])
    for g_ref, g_out in zip(*grads):
        assert torch.allclose(g_out, g_ref, atol=1e-9, rtol=1e-7)


@pytest.mark.parametrize("recompute_above", [0, 1 << 40], ids=["recomputed-blocks", "kept-intermediates"])
def test_absgrad_is_sum_of_per_pixel_absolute_gradients(recompute_above):
    W, H, n = 32, 32, 20
    means, quats, scales, opacities, _, viewmats, Ks = random_scene(n, W, H, seed=5)
    radii, means2d, depths, conics, _ = project(means, quats, scales, viewmats, Ks, W, H)
    colors = torch.rand(n, 3, dtype=means.dtype)
    m2d = means2d[0].detach().requires_grad_()
    absgrad = torch.zeros_like(m2d)
    c, _ = composite_tiles(
        m2d,
        conics[0],
        colors,
        opacities,
        radii[0],
        depths[0],
        W,
        H,
        absgrad_out=absgrad,
        recompute_above=recompute_above,
    )
    c.sum().backward()
    # Per-pixel gradients, one pixel at a time, with the reference.
    expected = torch.zeros_like(m2d)
    ref, _ = reference_composite(m2d, conics[0], colors, opacities, radii[0], depths[0], W, H)
    flat = ref.sum(-1).reshape(-1)
    for p in range(len(flat)):
        (g,) = torch.autograd.grad(flat[p], m2d, retain_graph=True)
        expected += g.abs()
    assert torch.allclose(absgrad, expected, atol=1e-9)
    assert absgrad.abs().sum() > 0


def test_rasterization_outputs_and_meta():
    W, H, n = 50, 30, 100
    means, quats, scales, opacities, sh, viewmats, Ks = random_scene(n, W, H, dtype=torch.float32)
    means.requires_grad_()
    colors, alphas, meta = rasterization(
        means, quats, scales, opacities, sh, viewmats, Ks, W, H, sh_degree=3, render_mode="RGB+ED", absgrad=True
    )
    assert colors.shape == (1, H, W, 4) and alphas.shape == (1, H, W, 1)
    for key in ("radii", "means2d", "depths", "conics", "width", "height", "n_cameras", "gaussian_ids"):
        assert key in meta
    assert meta["gaussian_ids"] is None and meta["n_cameras"] == 1
    # Expected depth lies between the nearest and farthest Gaussian wherever something was rendered.
    seen = alphas[0, ..., 0] > 0.5
    d = colors[0, ..., 3][seen]
    assert d.min() >= meta["depths"].min() - 1e-4 and d.max() <= meta["depths"].max() + 1e-4
    meta["means2d"].retain_grad()
    (colors.sum() + alphas.sum()).backward()
    assert means.grad is not None and torch.isfinite(means.grad).all()
    assert meta["means2d"].grad is not None and meta["means2d"].absgrad.shape == meta["means2d"].shape


def test_expected_depth_of_a_single_opaque_gaussian_is_its_z():
    means = torch.tensor([[0.0, 0.0, 4.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]])
    scales = torch.full((1, 3), 0.5)
    colors = torch.ones(1, 3)
    Ks = torch.tensor([[[40.0, 0, 16.5], [0, 40.0, 16.5], [0, 0, 1]]])  # the mean lands on a pixel centre
    out, alpha, _ = rasterization_torch(
        means, quats, scales, torch.ones(1) * 0.9, colors, torch.eye(4)[None], Ks, 32, 32, render_mode="RGB+ED"
    )
    centre = out[0, 16, 16]
    assert alpha[0, 16, 16, 0] == pytest.approx(0.9, abs=1e-3)
    assert centre[3] == pytest.approx(4.0, abs=1e-5)
    assert centre[:3] == pytest.approx(torch.full((3,), 0.9), abs=1e-3)
