"""The compiled projection, SH, tile-intersection and SSIM kernels against the torch pieces they replace (gsplat's
torch reference, the rasterizer's `intersect_tiles`, pytorch_msssim): values and every gradient in float64."""

from __future__ import annotations

import functools
import math
import shutil

import pytest
import torch
from pytorch_msssim import SSIM as MsSSIM

from reliable_depth._raster_kernels import load_composite_kernel
from reliable_depth._raster_kernels.autograd import Project, SHColors, ssim_hwc
from reliable_depth.compat import gsplat_torch_impl
from reliable_depth.rasterizer import composite_tiles, footprint, intersect_tiles, rasterization_torch

pytestmark = pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler")

_fully_fused_projection = gsplat_torch_impl("_fully_fused_projection")
_quat_scale_to_covar_preci = gsplat_torch_impl("_quat_scale_to_covar_preci")
_spherical_harmonics = gsplat_torch_impl("_spherical_harmonics")


@pytest.fixture(scope="module")
def module():
    kernel = load_composite_kernel()
    assert kernel is not None  # a compiler is here: a failed build is a failure, not a skip
    return kernel


def cameras(width, height, dtype=torch.float64):
    """Two cameras: the identity and one rotated and shifted, with a skewed, off-centre K."""
    a = 0.3
    rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=dtype)
    second = torch.eye(4, dtype=dtype)
    second[:3, :3], second[:3, 3] = rot, torch.tensor([0.2, -0.1, 0.4], dtype=dtype)
    viewmats = torch.stack([torch.eye(4, dtype=dtype), second])
    f = 0.9 * width
    K1 = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)
    K2 = torch.tensor([[1.1 * f, 2.0, 0.4 * width], [0, f, 0.6 * height], [0, 0, 1]], dtype=dtype)
    return viewmats, torch.stack([K1, K2])


def gaussians(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([3.0, 1.5, 2.0], dtype=dtype)
    means[:, 2] += 4.0  # some behind the near plane, many beyond the tangent clamp
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.4 + 0.01
    sh = torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.5
    return means, quats, scales, sh


def weighted_sum(outputs, seed=1):
    """A fixed random weighting of every float output (so each output's gradient path is exercised)."""
    g = torch.Generator().manual_seed(seed)
    total = 0
    for t in outputs:
        if t is not None and t.is_floating_point():
            total = total + (t * torch.randn(t.shape, generator=g, dtype=t.dtype)).sum()
    return total


@pytest.mark.parametrize("antialiased", [False, True])
def test_projection_and_its_backward_match_gsplat_torch_reference(module, antialiased):
    W, H = 64, 40
    viewmats, Ks = cameras(W, H)
    params = gaussians(300)[:3]

    def run(compiled):
        leaves = [t.clone().requires_grad_() for t in params]
        means, quats, scales = leaves
        if compiled:
            out = Project.apply(means, quats, scales, viewmats, Ks, W, H, 0.3, 0.01, 1e10, antialiased, module)
        else:
            covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False, triu=False)
            out = _fully_fused_projection(means, covars, viewmats, Ks, W, H, calc_compensations=antialiased)
        weighted_sum(out[1:]).backward()
        return list(out) + [t.grad for t in leaves]

    ref, got = run(False), run(True)
    radii = ref[0]
    assert (radii == 0).any() and (radii > 0).any()  # culled and visible Gaussians both present
    assert torch.equal(got[0], ref[0].int())
    for i, (x, r) in enumerate(zip(got[1:], ref[1:])):
        if r is None:
            assert x is None
            continue
        assert torch.allclose(x, r, atol=1e-10 * r.abs().max().item(), rtol=1e-9), i


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("per_camera", [False, True])
def test_sh_colours_and_backward_match_gsplat_torch_reference(module, degree, per_camera):
    viewmats, _ = cameras(32, 32)
    means, _, _, sh = gaussians(200, seed=degree)
    sh = 3 * sh  # large enough that some colours clamp at 0
    coeffs = torch.stack([sh, sh.flip(0)]) if per_camera else sh
    campos = torch.inverse(viewmats)[:, :3, 3]
    nb = (degree + 1) ** 2

    def run(compiled):
        m, c = means.clone().requires_grad_(), coeffs.clone().requires_grad_()
        if compiled:
            colors = SHColors.apply(nb, c, m, campos, module)
        else:
            shs = c.expand(2, -1, -1, -1) if c.dim() == 3 else c
            colors = torch.clamp_min(_spherical_harmonics(degree, m[None] - campos[:, None], shs[..., :nb, :]) + 0.5, 0)
        weighted_sum([colors]).backward()
        return colors, torch.zeros_like(m) if m.grad is None else m.grad, c.grad  # degree 0: no path to the means

    ref, got = run(False), run(True)
    assert (ref[0] == 0).any() and (ref[0] > 0).any()  # the clamp at 0 is exercised
    for x, r in zip(got, ref):
        assert torch.allclose(x, r, atol=1e-12 * max(r.abs().max().item(), 1.0), rtol=1e-10)
    assert (got[2][..., nb:, :] == 0).all()
    if degree > 0:
        assert got[1].abs().max() > 0  # the direction's gradient reaches the means


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tile_intersections_match_torch_order(module, dtype):
    W, H = 150, 70
    viewmats, Ks = cameras(W, H, dtype)
    means, quats, scales, _ = gaussians(800, seed=3, dtype=dtype)
    means[400:450] = means[350:400]  # equal depths: the order breaks ties by index
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False, triu=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmats[:1], Ks[:1], W, H)
    opac = torch.rand(800, generator=torch.Generator().manual_seed(0), dtype=dtype)
    half = footprint(conics[0], opac, radii[0])
    tw, th = math.ceil(W / 16), math.ceil(H / 16)
    tiles, ids = intersect_tiles(means2d[0], half, depths[0], 16, tw, th)
    counts, got = module.intersect_tiles(means2d[0], half, depths[0], 16, tw, th)
    assert len(ids) > 1000
    assert torch.equal(got, ids)
    assert torch.equal(counts, torch.bincount(tiles, minlength=tw * th))


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
def test_ssim_equals_pytorch_msssim_with_its_gradient(module, dtype, tol):
    g = torch.Generator().manual_seed(4)
    H, W = 37, 53
    gt = torch.rand(H, W, 3, generator=g, dtype=dtype)
    pred = (gt + 0.2 * torch.randn(H, W, 3, generator=g, dtype=dtype)).clamp(0, 1)
    reference = MsSSIM(data_range=1.0, size_average=True, channel=3).to(dtype)
    p_ref, p_got = pred.clone().requires_grad_(), pred.clone().requires_grad_()
    ref = reference(gt.permute(2, 0, 1)[None], p_ref.permute(2, 0, 1)[None])
    got = ssim_hwc(gt, p_got, 1.0, module)
    assert abs(got.item() - ref.item()) < tol
    (3.0 * ref).backward()
    (3.0 * got).backward()
    scale = p_ref.grad.abs().max().item()
    assert torch.allclose(p_got.grad, p_ref.grad, atol=(1e-5 if dtype == torch.float32 else 1e-12) * scale)


def test_ssim_declines_what_it_does_not_cover(module):
    x = torch.rand(8, 40, 3)
    assert ssim_hwc(x, x.clone(), 1.0, module) is None  # smaller than the window
    y = torch.rand(20, 20, 3, requires_grad=True)
    assert ssim_hwc(y, y.detach(), 1.0, module) is None  # a gradient for the first image


def test_compiled_rasterization_is_deterministic(module):
    """Two renders of one scene give bit-identical outputs and gradients (threads never change a sum's order)."""
    W, H = 96, 64
    viewmats, Ks = cameras(W, H, torch.float32)
    params = [t.float() for t in gaussians(2000, seed=5)]

    def run():
        means, quats, scales, sh = (t.clone().requires_grad_() for t in params)
        opac = torch.full((len(means),), 0.6, requires_grad=True)
        colors, alphas, meta = rasterization_torch(
            means, quats, scales, opac, sh, viewmats[:1], Ks[:1], W, H, sh_degree=3, render_mode="RGB+D",
            absgrad=True,
        )  # fmt: skip
        weighted_sum([colors, alphas]).backward()
        return [colors, alphas, meta["means2d"].absgrad, means.grad, quats.grad, scales.grad, sh.grad, opac.grad]

    first, second = run(), run()
    for a, b in zip(first, second):
        assert torch.equal(a, b)


def test_float32_vectorised_compositing_matches_float64_reference():
    """The float32 kernel (eight pixels at a time where the CPU has AVX2) against the float64 per-pixel reference on a
    scene where many pixels terminate early: outputs and gradients to float32 precision."""
    from test_rasterizer import composite_grads, dense_scene, reference_composite

    W, H, n = 61, 45, 150
    scene = dense_scene(n, W, H, seed=9)
    bg = torch.tensor([0.3, 0.1, 0.9, 0.5], dtype=torch.float64)
    ref = composite_grads(reference_composite, scene, W, H, bg)
    scene32 = tuple(t.float() if t.is_floating_point() else t for t in scene)
    cpp = functools.partial(composite_tiles, kernel="cpp")
    got = composite_grads(cpp, scene32, W, H, bg.float())
    ref[-1] = composite_grads(cpp, scene, W, H, bg)[-1]  # absgrad: the float64 kernel's (the reference has none)
    for i, (x, r) in enumerate(zip(got, ref)):
        assert r.abs().max() > 0, i
        assert torch.allclose(x.double(), r, atol=2e-4 * r.abs().max().item(), rtol=1e-3), i


def culling_scene(n, W, H, seed, dtype):
    """2D Gaussians of every kind the cut meets: round and elongated (rotated, up to 60:1), faint (opacity down to
    1/255, where the cut's ellipse shrinks to a point) and opaque, some centred off the image."""
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 40.0, H + 40.0]) - 20.0
    theta = torch.rand(n, generator=g, dtype=torch.float64) * math.pi
    s1 = torch.rand(n, generator=g, dtype=torch.float64) * 20 + 0.5
    s2 = s1 / (1 + 59 * torch.rand(n, generator=g, dtype=torch.float64) ** 2)
    c, s = torch.cos(theta), torch.sin(theta)
    cov = torch.stack([c * c * s1**2 + s * s * s2**2, c * s * (s1**2 - s2**2), s * s * s1**2 + c * c * s2**2], -1)
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    conics = torch.stack([cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det], -1)
    kind = torch.arange(n) % 4
    opac = torch.rand(n, generator=g, dtype=torch.float64) * 0.99
    opac = torch.where(kind == 1, 1 / 255 + torch.rand(n, generator=g, dtype=torch.float64) * 0.02, opac)
    opac = torch.where(kind == 2, torch.full_like(opac, 1 / 255) * (1 + 1e-6 * torch.arange(n)), opac)  # at the cut
    radii = torch.ceil(3 * torch.sqrt(torch.maximum(cov[:, 0], cov[:, 2]))).int()
    colors = torch.rand(n, 4, generator=g, dtype=torch.float64)
    depths = torch.rand(n, generator=g, dtype=torch.float64) + 1
    return [t.to(dtype) if t.is_floating_point() else t for t in (means2d, conics, colors, opac, radii, depths)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compositing_cut_changes_no_output_or_gradient(module, dtype):
    """The kernel visits only the pixels of each Gaussian's opacity-aware ellipse (alpha can reach 1/255 only where
    sigma <= ln(255 o)): colours, transmittance, last contributors and every per-intersection gradient equal, bit
    for bit, those of the uncut kernel that sends every pixel of every tile to the rules."""
    from reliable_depth.rasterizer import _busiest_first, pixel_extents

    W, H, ts = 77, 45, 16
    means2d, conics, colors, opac, radii, depths = culling_scene(400, W, H, seed=3, dtype=dtype)
    counts, ids = module.intersect_tiles(means2d, footprint(conics, opac, radii), depths, ts, 5, 3)
    offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
    order = _busiest_first(counts)
    g = torch.Generator().manual_seed(4)
    v_c, v_a = torch.rand(H, W, 4, generator=g, dtype=dtype), torch.rand(H, W, generator=g, dtype=dtype)
    runs = []
    for cull, ext in ((True, pixel_extents(conics, opac, radii)), (False, torch.full_like(means2d, 1e9))):
        args = (means2d, conics, colors, opac, ext.contiguous(), offsets, ids, order, W, H, ts)
        out_c, out_T, last, reach = module.forward(*args, cull=cull)  # the reach masks differ: cut vs uncut
        runs.append((out_c, out_T, last, module.backward(*args, out_T, last, reach, v_c, v_a, cull=cull)))
    assert (runs[0][1] < 1).float().mean() > 0.9 and runs[0][3].abs().sum() > 0  # the scene is covered
    for cut, full in zip(*runs):
        assert torch.equal(cut, full)
