"""The CPU rasterizer against gsplat's own torch reference pieces, a per-pixel reference of gsplat's kernel and the
earlier autograd compositing; both compositing kernels (compiled C++ and pure torch)."""

from __future__ import annotations

import functools
import math
import shutil

import pytest
import torch
from raster_reference import composite_tiles_autograd

import reliable_depth.rasterizer as rast
from reliable_depth.compat import gsplat_torch_impl
from reliable_depth.rasterizer import (
    ALPHA_THRESHOLD,
    MAX_ALPHA,
    TRANSMITTANCE_EPS,
    composite_tiles,
    intersect_tiles,
    rasterization,
    rasterization_torch,
)

_fully_fused_projection = gsplat_torch_impl("_fully_fused_projection")
_isect_tiles = gsplat_torch_impl("_isect_tiles")
_quat_scale_to_covar_preci = gsplat_torch_impl("_quat_scale_to_covar_preci")

# The compiled kernel needs a C++ compiler; where there is one, a failed build fails these tests (no silent skip).
HAS_COMPILER = shutil.which("c++") is not None
KERNELS = [
    pytest.param("cpp", marks=pytest.mark.skipif(not HAS_COMPILER, reason="no C++ compiler")),
    "torch",
]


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


def reference_composite(
    means2d, conics, colors, opacities, radii, depths, width, height, background=None, stats=None, **_
):
    """Every pixel against every Gaussian in depth order, with the rules of gsplat's rasterize_to_pixels kernel.

    `stats`, a dict, receives "stopped": the number of pixels that terminated early.
    """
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
    if stats is not None:
        stats["stopped"] = int(done.sum())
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


# Every compositing implementation under test: the two kernels of composite_tiles and the earlier autograd one
# (keeping its [A, P, B] intermediates or recomputing them block by block in backward).
COMPOSITORS = {
    "cpp": functools.partial(composite_tiles, kernel="cpp"),
    # A small depth block and chunk budget exercise block-wise early termination and multi-chunk tiling.
    "torch": functools.partial(composite_tiles, kernel="torch", depth_block=7, max_chunk_elements=2000),
    "autograd-recomputed": functools.partial(composite_tiles_autograd, recompute_above=0, depth_block=7),
    "autograd-kept": functools.partial(composite_tiles_autograd, recompute_above=1 << 40),
}
IMPLS = [
    pytest.param(k, marks=pytest.mark.skipif(not HAS_COMPILER, reason="no C++ compiler")) if k == "cpp" else k
    for k in COMPOSITORS
]
FAST_IMPLS = [k for k in IMPLS if k != "autograd-recomputed"]  # where the per-pixel reference dominates the time


def dense_scene(n, width, height, seed):
    """Projected Gaussians dense and opaque enough that many pixels terminate early."""
    means, quats, scales, opacities, _, viewmats, Ks = random_scene(n, width, height, seed=seed)
    # Larger and more opaque than random_scene's: transmittance reaches 1e-4 in many pixels.
    radii, means2d, depths, conics, _ = project(means, quats, 3 * scales, viewmats, Ks, width, height)
    opacities = 0.5 + 0.5 * opacities
    # Above o = 0.35 a Gaussian reaches alpha 1/255 beyond gsplat's 3-sigma radius, which decides the tiles (as in
    # gsplat) while the per-pixel reference has no tiles: a doubled radius leaves the exact opacity-aware footprint.
    radii = radii * 2
    colors = torch.rand(n, 4, generator=torch.Generator().manual_seed(seed), dtype=means.dtype)  # RGB + a depth
    colors[:, 3] = depths[0]
    return means2d[0], conics[0], colors, opacities, radii[0], depths[0]


@functools.lru_cache(maxsize=2)
def reference_case(width, height, n):
    """A dense scene, a background and the per-pixel reference's render of it (computed once per size)."""
    scene = dense_scene(n, width, height, seed=n)
    bg = torch.tensor([0.2, 0.5, 0.7, 0.0], dtype=scene[0].dtype)
    stats = {}
    ref = reference_composite(*scene, width, height, background=bg, stats=stats)
    return scene, bg, ref, stats["stopped"]


@pytest.mark.parametrize("impl", FAST_IMPLS)
@pytest.mark.parametrize("width,height,n", [(40, 30, 80), (67, 33, 150)])
def test_compositing_matches_per_pixel_reference(impl, width, height, n):
    scene, bg, (ref_c, ref_a), stopped = reference_case(width, height, n)
    out_c, out_a = COMPOSITORS[impl](*scene, width, height, background=bg)
    assert stopped > 20  # termination at transmittance 1e-4 actually happens
    assert torch.allclose(out_c, ref_c, atol=1e-10)
    assert torch.allclose(out_a, ref_a, atol=1e-10)


def composite_grads(fn, scene, width, height, background):
    """Outputs and gradients of a fixed weighting of colours (incl. the depth channel) and alpha."""
    m2d, con, colors, opacities, radii, depths = scene
    leaves = [t.detach().clone().requires_grad_() for t in (m2d, con, colors, opacities, background)]
    absgrad = torch.zeros_like(m2d)
    kwargs = {} if fn is reference_composite else {"absgrad_out": absgrad}
    c, a = fn(*leaves[:4], radii, depths, width, height, background=leaves[4], **kwargs)
    weights = torch.linspace(-1, 1, c.numel(), dtype=c.dtype).reshape(c.shape)
    ((c * weights).sum() + (a * a.detach().flip(0)).sum()).backward()
    return [c, a] + [t.grad for t in leaves] + [absgrad]


@pytest.mark.parametrize("impl", IMPLS)
def test_gradients_match_reference_and_autograd(impl):
    W, H, n = 36, 28, 70
    scene = dense_scene(n, W, H, seed=3)
    bg = torch.tensor([0.3, 0.1, 0.9, 0.5], dtype=scene[0].dtype)
    ref = composite_grads(reference_composite, scene, W, H, bg)
    old = composite_grads(composite_tiles_autograd, scene, W, H, bg)
    out = composite_grads(COMPOSITORS[impl], scene, W, H, bg)
    names = ["colors_out", "alpha_out", "means2d", "conics", "colors", "opacities", "background"]
    for name, r, o, x in zip(names, ref, old, out):
        assert r.abs().max() > 0, name  # every gradient is exercised
        assert torch.allclose(x, r, atol=1e-9 * r.abs().max().item(), rtol=1e-7), name
        assert torch.allclose(x, o, atol=1e-10 * o.abs().max().item(), rtol=1e-8), name
    assert torch.allclose(out[-1], old[-1], atol=1e-10 * old[-1].abs().max().item(), rtol=1e-8)  # absgrad


@functools.lru_cache(maxsize=1)
def absgrad_case():
    """A small scene and its expected absgrad: per-pixel gradients of the reference, one pixel at a time."""
    W, H, n = 32, 32, 20
    means, quats, scales, opacities, _, viewmats, Ks = random_scene(n, W, H, seed=5)
    radii, means2d, depths, conics, _ = project(means, quats, scales, viewmats, Ks, W, H)
    colors = torch.rand(n, 3, generator=torch.Generator().manual_seed(5), dtype=means.dtype)
    scene = (means2d[0].detach(), conics[0], colors, opacities, radii[0], depths[0], W, H)
    m2d = scene[0].clone().requires_grad_()
    expected = torch.zeros_like(m2d)
    ref, _ = reference_composite(m2d, *scene[1:])
    flat = ref.sum(-1).reshape(-1)
    for p in range(len(flat)):
        (g,) = torch.autograd.grad(flat[p], m2d, retain_graph=True)
        expected += g.abs()
    return scene, expected


@pytest.mark.parametrize("impl", FAST_IMPLS)
def test_absgrad_is_sum_of_per_pixel_absolute_gradients(impl):
    scene, expected = absgrad_case()
    m2d = scene[0].clone().requires_grad_()
    absgrad = torch.zeros_like(m2d)
    c, _ = COMPOSITORS[impl](m2d, *scene[1:], absgrad_out=absgrad)
    c.sum().backward()
    assert absgrad.abs().sum() > 0
    assert torch.allclose(absgrad, expected, atol=1e-9)


@pytest.mark.skipif(not HAS_COMPILER, reason="no C++ compiler")
def test_kernels_agree_in_float32():
    """The two kernels make the same discrete decisions in float32 on a larger frame with many tiles."""
    W, H, n = 150, 70, 1500
    means, quats, scales, opacities, _, viewmats, Ks = random_scene(n, W, H, seed=11, dtype=torch.float32)
    radii, means2d, depths, conics, _ = project(means, quats, scales, viewmats, Ks, W, H)
    scene = (means2d[0], conics[0], torch.rand(n, 4, dtype=torch.float32), opacities, radii[0], depths[0])
    bg = torch.tensor([0.3, 0.1, 0.9, 0.0])
    cpp = composite_grads(COMPOSITORS["cpp"], scene, W, H, bg)
    tch = composite_grads(COMPOSITORS["torch"], scene, W, H, bg)
    for x, y in zip(cpp, tch):
        assert torch.allclose(x, y, atol=2e-5 * y.abs().max().item(), rtol=1e-4)


def test_unknown_kernel_is_a_clear_error(monkeypatch):
    args = dense_scene(10, 16, 16, seed=0) + (16, 16)
    with pytest.raises(ValueError, match="compositing kernel"):
        composite_tiles(*args, kernel="cuda")
    monkeypatch.setenv("RELIABLE_DEPTH_RASTER_KERNEL", "fast")
    with pytest.raises(ValueError, match="RELIABLE_DEPTH_RASTER_KERNEL"):
        composite_tiles(*args)
    monkeypatch.setenv("RELIABLE_DEPTH_RASTER_KERNEL", "torch")
    assert rast.composite_kernel() == "torch"


def splatfacto_call(params, viewmats, Ks, W, H, render_mode, sh_degree, rasterize_mode):
    """`rasterization` as reliable_depth/models/splatfacto_masked.py calls it during training."""
    means, quats, scales, opacities, sh = params
    return rasterization(
        means=means,
        quats=quats,
        scales=torch.exp(scales),
        opacities=torch.sigmoid(opacities).squeeze(-1),
        colors=sh,
        viewmats=viewmats,
        Ks=Ks,
        width=W,
        height=H,
        packed=False,
        near_plane=0.01,
        far_plane=1e10,
        render_mode=render_mode,
        sh_degree=sh_degree,
        sparse_grad=False,
        absgrad=True,
        rasterize_mode=rasterize_mode,
    )


@pytest.mark.parametrize(
    "render_mode,sh_degree,rasterize_mode",
    [("RGB+D", 3, "classic"), ("RGB", 1, "classic"), ("RGB+ED", 3, "antialiased")],
)
def test_splatfacto_call_pattern_matches_autograd_path(monkeypatch, render_mode, sh_degree, rasterize_mode):
    """Renders, gradients of every Gaussian parameter and absgrad through `rasterization` (float64): each kernel
    against the earlier autograd compositing."""
    W, H, n = 45, 30, 120
    means, quats, scales, opacities, sh, viewmats, Ks = random_scene(n, W, H, seed=7)
    params = (means, quats, torch.log(scales), torch.logit(opacities)[:, None], sh)
    target = torch.rand(1, H, W, 3, generator=torch.Generator().manual_seed(1), dtype=means.dtype)

    def run():
        leaves = [t.detach().clone().requires_grad_() for t in params]
        colors, alphas, meta = splatfacto_call(leaves, viewmats, Ks, W, H, render_mode, sh_degree, rasterize_mode)
        rgb = torch.clamp(colors[..., :3] + (1 - alphas) * 0.5, 0.0, 1.0)
        loss = (rgb - target).abs().mean()
        if render_mode != "RGB":
            loss = loss + 0.1 * (colors[..., 3] ** 2).mean()
        meta["means2d"].retain_grad()
        loss.backward()
        return [colors, alphas, meta["means2d"].grad, meta["means2d"].absgrad] + [t.grad for t in leaves]

    outputs = {}
    kernels = ["torch"] + (["cpp"] if HAS_COMPILER else [])
    for kernel in kernels:
        monkeypatch.setenv("RELIABLE_DEPTH_RASTER_KERNEL", kernel)
        before = rast.BACKEND_CALLS["torch"]
        outputs[kernel] = run()
        assert rast.BACKEND_CALLS["torch"] == before + 1  # issue 13: the dispatcher counts its CPU calls
    monkeypatch.setattr(rast, "composite_tiles", composite_tiles_autograd)
    old = run()
    for kernel in kernels:
        for i, (x, y) in enumerate(zip(outputs[kernel], old)):
            assert y.abs().max() > 0, i
            assert torch.allclose(x, y, atol=1e-10 * y.abs().max().item(), rtol=1e-8), (kernel, i)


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


def reload_kernel_with_compiler(monkeypatch, cxx: str) -> None:
    """Forget the loaded compositing kernel so the next composite_kernel() builds it again with `cxx`
    (kernel choice automatic)."""
    from reliable_depth import _raster_kernels

    monkeypatch.setattr(_raster_kernels, "_TRIED", False)
    monkeypatch.setattr(_raster_kernels, "_KERNEL", None)
    monkeypatch.setattr(_raster_kernels, "LOAD_ERROR", None)
    monkeypatch.setenv("CXX", cxx)
    monkeypatch.delenv("RELIABLE_DEPTH_RASTER_KERNEL", raising=False)


def test_without_a_compiler_the_torch_kernel_takes_over(monkeypatch):
    from reliable_depth import _raster_kernels

    reload_kernel_with_compiler(monkeypatch, "no-such-c++-compiler")
    assert rast.composite_kernel() == "torch"
    assert "no-such-c++-compiler" in _raster_kernels.LOAD_ERROR
    monkeypatch.setenv("RELIABLE_DEPTH_RASTER_KERNEL", "cpp")
    with pytest.raises(RuntimeError, match="unavailable"):
        rast.composite_kernel()


@pytest.mark.skipif(not HAS_COMPILER, reason="no C++ compiler")
def test_kernel_build_is_cached_and_a_failing_compiler_falls_back(monkeypatch, tmp_path):
    from reliable_depth import _raster_kernels

    monkeypatch.setenv("RELIABLE_DEPTH_KERNEL_CACHE", str(tmp_path))
    first = _raster_kernels.build("c++")
    stamp = first.stat().st_mtime_ns
    assert first.parent == tmp_path and _raster_kernels.build("c++") == first and first.stat().st_mtime_ns == stamp
    assert _raster_kernels.CompositeKernel(first).lib.rd_composite_forward_f32 is not None
    # A compiler that exists but fails: no kernel, the reason recorded, the torch path runs.
    reload_kernel_with_compiler(monkeypatch, "false")
    assert rast.composite_kernel() == "torch"
    assert "false failed" in _raster_kernels.LOAD_ERROR
    assert list(tmp_path.glob("tmp*")) == []  # no half-written library left behind
