"""Parity of two rasterizers, and a per-pixel account of where they differ (the benchmark's parity phases).

`compare_renders` / `compare_gradients` run two rasterizers with gsplat's interface on the same inputs (a random
scene from `random_scene`, or a trained model's Gaussians from `view_params`) and summarise the differences.

gsplat's kernel and the torch rasterizer make the same discrete decisions in float32 (a Gaussian is skipped below
alpha = 1/255, compositing stops where transmittance would fall to 1e-4, a Gaussian reaches only the tiles its
3-sigma radius touches, Gaussians are taken in depth order), but compute the values behind them differently (gsplat
is built with --use_fast_math). Where a value sits within rounding of a threshold the two can decide differently,
and that pixel then differs by up to that Gaussian's whole contribution (about 1/255 x colour for the alpha cut),
however exact the rest of the arithmetic is.

`explain_pixels` recomputes a differing pixel in float64 with gsplat's rules, finds the decisions that lie within a
small relative margin of their threshold, and tries flipping them (one at a time, then in pairs): the pixel counts
as explained when one decision set reproduces gsplat's value and another the torch value, both to `tol`.
"""

from __future__ import annotations

import itertools
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics
from torch import Tensor

from reliable_depth.rasterizer import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_EPS, footprint


def error_summary(ref: Tensor, other: Tensor, thresholds: Sequence[float] = (1e-3, 1e-4)) -> Dict:
    """Max / mean abs error and how many pixels exceed each threshold (max over channels), with quantiles."""
    per_pixel = (ref - other).abs().reshape(-1, ref.shape[-1]).amax(-1)
    q = torch.quantile(per_pixel.float().cpu()[: 1 << 24], torch.tensor([0.5, 0.99, 0.9999])).tolist()
    return {
        "max_abs": per_pixel.max().item(),
        "mean_abs": (ref - other).abs().mean().item(),
        "pixels": per_pixel.numel(),
        **{f"pixels_over_{t:g}": int((per_pixel > t).sum()) for t in thresholds},
        "p50": q[0],
        "p99": q[1],
        "p99.99": q[2],
    }


def project64(means, quats, scales, opacities, shs, viewmat, K, width, height, sh_degree):
    """Projection and SH colours of one camera in float64 (gsplat's torch reference), on the CPU."""
    f64 = [t.detach().double().cpu() for t in (means, quats, scales, opacities, shs, viewmat, K)]
    means, quats, scales, opacities, shs, viewmat, K = f64
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmat, K, width, height)
    campos = torch.inverse(viewmat)[:, None, :3, 3]
    colors = _spherical_harmonics(sh_degree, means[None] - campos, shs[None, :, : (sh_degree + 1) ** 2, :])
    colors = torch.clamp_min(colors + 0.5, 0.0)
    return {
        "means2d": means2d[0],
        "conics": conics[0],
        "depths": depths[0],
        "opacities": opacities,
        "colors": colors[0],
    }


def tile_members(means2d: Tensor, half_extents: Tensor, px: int, py: int, tile_size: int = 16) -> Tensor:
    """Ids of the Gaussians whose tile rectangle (floor / ceil of mean -/+ extent, as gsplat) holds pixel (px, py)."""
    tx, ty = px // tile_size, py // tile_size
    r = half_extents.to(means2d.dtype)
    lo = torch.floor((means2d - r) / tile_size)
    hi = torch.ceil((means2d + r) / tile_size)
    inside = (lo[:, 0] <= tx) & (tx < hi[:, 0]) & (lo[:, 1] <= ty) & (ty < hi[:, 1]) & (half_extents > 0).all(-1)
    return torch.nonzero(inside).squeeze(-1)


def _composite(alpha: Tensor, keep: Tensor, colors: Tensor, stop_flip: Optional[int] = None) -> Tensor:
    """gsplat's front-to-back loop for one pixel, vectorised; `stop_flip` toggles the stop decision at one index."""
    a = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_before = torch.cat([a.new_ones(1), torch.cumprod(1 - a, 0)[:-1]])
    stop = keep & (t_before * (1 - a) <= TRANSMITTANCE_EPS)
    if stop_flip is not None:
        stop[stop_flip] = ~stop[stop_flip]
    first = int(torch.nonzero(stop)[0]) if stop.any() else len(a)
    w = (a * t_before)[:first]
    return torch.cat([(w[:, None] * colors[:first]).sum(0), w.sum()[None]])


def explain_pixel(
    px: int,
    py: int,
    p64: Dict[str, Tensor],
    members_a: Tensor,
    members_b: Tensor,
    value_a: Tensor,
    value_b: Tensor,
    margin: float = 1e-3,
    order_margin: float = 1e-5,
    tol: float = 1e-4,
    max_per_kind: int = 8,
) -> Dict:
    """Account for one pixel where implementation A (gsplat) and B (torch) differ; values are RGB + alpha."""
    members = torch.unique(torch.cat([members_a, members_b]))
    order = members[torch.argsort(p64["depths"][members], stable=True)]
    in_a = torch.isin(order, members_a)
    in_b = torch.isin(order, members_b)
    d = p64["means2d"][order] - torch.tensor([px + 0.5, py + 0.5], dtype=torch.float64)
    a_, b_, c_ = p64["conics"][order].unbind(-1)
    sigma = 0.5 * (a_ * d[:, 0] ** 2 + c_ * d[:, 1] ** 2) + b_ * d[:, 0] * d[:, 1]
    alpha = torch.clamp(p64["opacities"][order] * torch.exp(-sigma), max=MAX_ALPHA)
    colors = p64["colors"][order]
    keep_a = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & in_a

    # Decisions within `margin` (relative) of their threshold, nearest first.
    cands = []
    rel_alpha = ((alpha - ALPHA_THRESHOLD).abs() / ALPHA_THRESHOLD).tolist()
    for j in range(len(order)):
        if sigma[j] >= 0 and rel_alpha[j] <= margin and in_a[j]:
            cands.append((rel_alpha[j], "alpha", j))
        if in_a[j] != in_b[j] and sigma[j] >= 0 and alpha[j] >= ALPHA_THRESHOLD:
            cands.append((0.0, "tile", j))
    a_all = torch.where(keep_a, alpha, torch.zeros_like(alpha))
    t_next = torch.cumprod(1 - a_all, 0)
    rel_t = ((t_next - TRANSMITTANCE_EPS).abs() / TRANSMITTANCE_EPS).tolist()
    for j in range(len(order)):
        if keep_a[j] and rel_t[j] <= margin:
            cands.append((rel_t[j], "transmittance", j))
    dep = p64["depths"][order]
    for j in range(len(order) - 1):
        gap = float((dep[j + 1] - dep[j]).abs() / dep[j].abs().clamp(min=1e-12))
        if gap <= order_margin and (keep_a[j] or keep_a[j + 1]):
            cands.append((gap, "order", j))
    # The nearest few of each kind: near-ties in depth order are common among densified near-duplicates and would
    # crowd the alpha and transmittance cuts out of one shared list.
    by_kind: Dict[str, List] = {}
    for c in sorted(cands):
        by_kind.setdefault(c[1], []).append(c)
    cands = [c for kind in by_kind.values() for c in kind[:max_per_kind]]

    def value(flips) -> Tensor:
        keep, perm, stop_flip = keep_a.clone(), torch.arange(len(order)), None
        for _, kind, j in flips:
            if kind in ("alpha", "tile"):
                keep[j] = ~keep[j]
            elif kind == "transmittance":
                stop_flip = j
            else:
                perm[j], perm[j + 1] = perm[j + 1].clone(), perm[j].clone()
        return _composite(alpha[perm], keep[perm], colors[perm], stop_flip)

    trials: List = [()] + [(c,) for c in cands] + list(itertools.combinations(cands, 2))
    values = [value(f) for f in trials]
    err_a = [float((v - value_a.double().cpu()).abs().max()) for v in values]
    err_b = [float((v - value_b.double().cpu()).abs().max()) for v in values]
    ia, ib = min(range(len(trials)), key=err_a.__getitem__), min(range(len(trials)), key=err_b.__getitem__)
    explained = err_a[ia] <= tol and err_b[ib] <= tol and ia != ib
    flipped = set(trials[ia]) ^ set(trials[ib])
    return {
        "pixel": [px, py],
        "abs_diff": float((value_a - value_b).abs()[:3].max()),
        "explained": explained,
        "decisions": sorted({kind for _, kind, _ in flipped}) if explained else [],
        "margin": max((m for m, _, _ in flipped), default=None) if explained else None,
        "fit_a": err_a[ia],
        "fit_b": err_b[ib],
        "candidates": len(cands),
    }


def explain_pixels(
    params: Sequence[Tensor],
    width: int,
    height: int,
    sh_degree: int,
    rgb_a: Tensor,
    alpha_a: Tensor,
    meta_a: Dict,
    rgb_b: Tensor,
    alpha_b: Tensor,
    meta_b: Dict,
    threshold: float = 1e-3,
    max_pixels: int = 300,
) -> Dict:
    """Explain the pixels (up to `max_pixels`, worst first) where two renders of one camera differ by > threshold.

    params: means, quats, scales, opacities, SH [N, K, 3], viewmat [1, 4, 4], K [1, 3, 3] as rendered. rgb_*:
    [H, W, 3]; alpha_*: [H, W, 1]; meta_*: each rasterizer's meta (means2d, radii; conics / opacities for B's
    footprint). A is gsplat (tiles from its 3-sigma radii), B the torch rasterizer (its opacity-aware footprint).
    """
    diff = (rgb_a - rgb_b).abs().amax(-1)
    flat = diff.reshape(-1)
    over = torch.nonzero(flat > threshold).squeeze(-1)
    n_over = len(over)
    over = over[torch.argsort(flat[over], descending=True)][:max_pixels].cpu()
    p64 = project64(*params, width, height, sh_degree)
    m2d_a = meta_a["means2d"][0].detach().cpu()
    ext_a = meta_a["radii"][0].detach().cpu()[:, None].expand(-1, 2)
    m2d_b = meta_b["means2d"][0].detach().cpu()
    ext_b = footprint(meta_b["conics"][0].cpu(), meta_b["opacities"][0].cpu(), meta_b["radii"][0].cpu())
    rows = []
    for idx in over.tolist():
        py, px = divmod(idx, width)
        va = torch.cat([rgb_a[py, px], alpha_a[py, px]]).cpu()
        vb = torch.cat([rgb_b[py, px], alpha_b[py, px]]).cpu()
        rows.append(
            explain_pixel(px, py, p64, tile_members(m2d_a, ext_a, px, py), tile_members(m2d_b, ext_b, px, py), va, vb)
        )
    unexplained = [r for r in rows if not r["explained"]]
    kinds: Dict[str, int] = {}
    for r in rows:
        for k in r["decisions"]:
            kinds[k] = kinds.get(k, 0) + 1
    radii_differ = int((meta_a["radii"][0].cpu() != meta_b["radii"][0].cpu()).sum())
    below = flat[flat <= threshold]
    complete = len(rows) == n_over
    return {
        "threshold": threshold,
        "pixels_over": n_over,
        "analysed": len(rows),
        "explained": len(rows) - len(unexplained),
        "explained_by": kinds,
        "max_abs_unexplained": max((r["abs_diff"] for r in unexplained), default=0.0),
        # Over every pixel but the explained flips; only a bound when every pixel above the threshold was analysed.
        "max_abs_without_explained_flips": max(
            [float(below.max()) if len(below) else 0.0] + [r["abs_diff"] for r in unexplained]
        )
        if complete
        else None,
        "max_margin_of_explained": max((r["margin"] for r in rows if r["explained"]), default=None),
        "gaussians_with_different_radii": radii_differ,
        "worst": rows[:5],
        "unexplained_examples": unexplained[:5],
    }


# ---------------------------------------------------------------------------------------------------------------
# Two rasterizers on the same inputs

Rasterizer = Callable[..., Tuple[Tensor, Tensor, Dict]]
"""A function with gsplat.rendering.rasterization's interface."""


def random_scene(n: int, width: int, height: int, device: str, seed: int = 0) -> List[Tensor]:
    """The 7 rasterizer inputs of n random Gaussians in front of one pinhole camera (SH degree 3)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([2.0, 1.0, 1.5])
    means[:, 2] += 7.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.15 + 0.01
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    sh = torch.randn(n, 16, 3, generator=g) * 0.3
    f = 0.8 * width
    Ks = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]])
    return [t.to(device) for t in (means, quats, scales, opac, sh, torch.eye(4)[None], Ks)]


def compare_renders(
    params: Sequence[Tensor], width: int, height: int, fn_a: Rasterizer, fn_b: Rasterizer, sh_degree: int = 3
) -> Dict:
    """Render one camera with both rasterizers (no grad): error summaries and the per-pixel account of colours."""
    with torch.no_grad():
        a_c, a_a, a_m = fn_a(*params, width, height, sh_degree=sh_degree, render_mode="RGB+ED", packed=False)
        b_c, b_a, b_m = fn_b(*params, width, height, sh_degree=sh_degree, render_mode="RGB+ED", packed=False)
    seen = (a_a > 0.05).expand_as(a_c[..., 3:])
    t = time.perf_counter()
    account = explain_pixels(
        params, width, height, sh_degree, a_c[0, ..., :3], a_a[0], a_m, b_c[0, ..., :3], b_a[0], b_m
    )
    depth_diff = (a_c[..., 3:] - b_c[..., 3:]).abs()[seen]
    return {
        "rgb": error_summary(a_c[..., :3], b_c[..., :3]),
        "alpha": error_summary(a_a, b_a),
        "depth_where_alpha_over_0.05": {
            "max_abs": depth_diff.max().item() if depth_diff.numel() else None,
            "mean_abs": depth_diff.mean().item() if depth_diff.numel() else None,
        },
        "rgb_over_1e-3_explained": account,
        "explain_seconds": time.perf_counter() - t,
    }


def compare_gradients(params: Sequence[Tensor], width: int, height: int, fn_a: Rasterizer, fn_b: Rasterizer) -> Dict:
    """Gradients of a fixed weighting of both rasterizers' outputs w.r.t. the Gaussians (params: the 7 rasterizer
    inputs, camera last): max, mean and 99.99th percentile of the absolute difference, and A's largest gradient."""
    grads = {}
    for name, fn in (("a", fn_a), ("b", fn_b)):
        leaves = [t.detach().clone().requires_grad_(True) for t in params[:5]]
        colors, alphas, _ = fn(*leaves, *params[5:], width, height, sh_degree=3, render_mode="RGB+ED", packed=False)
        w = torch.linspace(0, 1, colors.numel(), device=colors.device).reshape(colors.shape)
        ((colors * w).sum() + alphas.sum()).backward()
        grads[name] = [t.grad for t in leaves]
    res = {}
    for key, ga, gb in zip(("means", "quats", "scales", "opacities", "sh"), grads["a"], grads["b"]):
        d = (ga - gb).abs()
        res[f"grad_{key}"] = {
            "max_abs": d.max().item(),
            "mean_abs": d.mean().item(),
            "ref_max_abs": ga.abs().max().item(),
            "p99.99_abs": torch.quantile(d.reshape(-1).float()[: 1 << 24].cpu(), 0.9999).item(),
        }
    return res


def random_parity(width: int, height: int, n: int, seed: int, device: str, fn_a: Rasterizer, fn_b: Rasterizer) -> Dict:
    """Rasterizer A (gsplat CUDA) vs B (torch) on one random scene: outputs, per-pixel account, gradients."""
    scene = random_scene(n, width, height, device, seed)
    return {**compare_renders(scene, width, height, fn_a, fn_b), **compare_gradients(scene, width, height, fn_a, fn_b)}


def view_params(model, cameras, i: int) -> Tuple[List[Tensor], int, int]:
    """The rasterizer inputs of a trained Splatfacto model's Gaussians seen from camera i, and its width and height."""
    from nerfstudio.models.splatfacto import get_viewmat

    cam = cameras[i : i + 1].to(model.device)
    params = [
        model.means.detach(),
        model.quats.detach(),
        torch.exp(model.scales).detach(),
        torch.sigmoid(model.opacities).squeeze(-1).detach(),
        torch.cat((model.features_dc[:, None, :], model.features_rest), dim=1).detach(),
        get_viewmat(cam.camera_to_worlds),
        cam.get_intrinsics_matrices().to(model.device),
    ]
    return params, int(cam.width.item()), int(cam.height.item())
