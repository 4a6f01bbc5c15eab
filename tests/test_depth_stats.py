"""The depth error statistics (reliable_depth.depth_metrics) and their three callers against a direct computation:
the alignment record, the mask validation and ns-eval, with their own pixel choices and empty cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from reliable_depth.alignment import error_stats
from reliable_depth.depth_metrics import depth_errors
from reliable_depth.masks import split_stats
from reliable_depth.models.evaluation import depth_metrics


def reference(pairs):
    """MAE, AbsRel, RMSE of (pred, gt) pairs, one pixel at a time in Python floats."""
    pairs = [(float(p), float(g)) for p, g in pairs]
    n = len(pairs)
    return {
        "mae": math.fsum(abs(p - g) for p, g in pairs) / n,
        "abs_rel": math.fsum(abs(p - g) / g for p, g in pairs) / n,
        "rmse": math.sqrt(math.fsum((p - g) ** 2 for p, g in pairs) / n),
    }


def frames(seed=0, shape=(7, 11)):
    """A metric depth map with holes (0), a prediction with holes, and a random mask."""
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 100.0, shape).astype(np.float32)
    gt[rng.random(shape) < 0.25] = 0
    pred = (gt * rng.uniform(0.6, 1.4, shape) + rng.normal(0, 2, shape)).clip(0).astype(np.float32)
    pred[rng.random(shape) < 0.1] = 0
    return pred, gt, rng.random(shape) < 0.5


@pytest.mark.parametrize("kind", ["numpy", "torch64", "torch32"])
def test_depth_errors_match_a_direct_computation(kind):
    pred, gt, _ = frames(1)
    v = (gt > 0) & (pred > 0)
    want = reference(zip(pred[v], gt[v]))
    if kind == "numpy":
        got, rel = depth_errors(pred[v].astype(np.float64) - gt[v], gt[v].astype(np.float64)), 1e-12
    else:
        dtype = torch.float64 if kind == "torch64" else torch.float32
        p, g = torch.from_numpy(pred[v]).to(dtype), torch.from_numpy(gt[v]).to(dtype)
        got, rel = depth_errors(p - g, g), (1e-12 if kind == "torch64" else 1e-5)
    assert list(got) == ["mae", "abs_rel", "rmse"]
    assert all(type(x) is float for x in got.values())
    assert got == pytest.approx(want, rel=rel)


@pytest.mark.parametrize("empty", [np.zeros(0), torch.zeros(0)])
def test_depth_errors_of_no_pixel_are_nan(empty):
    assert all(math.isnan(x) for x in depth_errors(empty, empty).values())


def test_alignment_error_stats_scores_the_mask_where_the_prediction_is_defined():
    pred, gt, mask = frames(2)
    m = mask & (gt > 0)
    sel = m & (pred > 0)
    got = error_stats(pred, gt, m)
    assert got["n"] == int(sel.sum()) > 0
    assert {k: got[k] for k in ("mae", "abs_rel", "rmse")} == pytest.approx(reference(zip(pred[sel], gt[sel])))
    # no mask pixel, or none with a prediction: NaN and n 0
    for none in (np.zeros_like(mask), m & (pred == 0)):
        empty = error_stats(pred, gt, none)
        assert empty["n"] == 0 and all(math.isnan(empty[k]) for k in ("mae", "abs_rel", "rmse"))


def test_mask_validation_stats_inside_and_outside_and_an_empty_side():
    pred, gt, mask = frames(3)
    valid = (gt > 0) & (pred > 0)
    out = split_stats([mask], [pred], [gt])
    for side, sel in (("in", valid & mask), ("out", valid & ~mask)):
        want = reference(zip(pred[sel], gt[sel]))
        assert {k: out[f"{k}_{side}"] for k in want} == pytest.approx(want, rel=1e-12)
    # an empty side says None (JSON's null), not NaN
    out = split_stats([np.zeros_like(mask)], [pred], [gt])
    assert out["n_inside"] == 0 and out["mae_in"] is None and out["abs_rel_in"] is None and out["rmse_in"] is None
    assert out["mae_out"] == pytest.approx(reference(zip(pred[valid], gt[valid]))["mae"], rel=1e-12)


def test_eval_depth_metrics_score_ground_truth_up_to_the_max_depth_only():
    pred, gt, _ = frames(4)
    g = torch.from_numpy(gt).double()
    g[0, 0], g[0, 1] = math.nan, math.inf  # not finite: never scored
    p = torch.from_numpy(pred).double()
    sel = np.isfinite(g.numpy()) & (g.numpy() > 0) & (g.numpy() <= 50.0)
    got = depth_metrics(p, g, max_depth=50.0)
    assert list(got) == ["depth_abs_rel", "depth_rmse", "depth_mae", "depth_gt_pixels"]
    assert got["depth_gt_pixels"] == float(sel.sum()) < float((gt > 0).sum())
    want = reference(zip(pred[sel], g.numpy()[sel]))
    assert [got["depth_mae"], got["depth_abs_rel"], got["depth_rmse"]] == pytest.approx(
        [want["mae"], want["abs_rel"], want["rmse"]], rel=1e-12
    )
    # every ground truth beyond the max depth, or none at all: NaN and 0 pixels
    for none in (torch.full_like(g, 90.0), None):
        empty = depth_metrics(p, none, max_depth=80.0)
        assert empty["depth_gt_pixels"] == 0.0
        assert all(math.isnan(empty[k]) for k in ("depth_abs_rel", "depth_rmse", "depth_mae"))


def test_the_three_callers_agree_on_the_same_pixels():
    pred, gt, _ = frames(5)
    sel = (gt > 0) & (pred > 0)
    a = error_stats(pred, gt, gt > 0)
    m = split_stats([np.ones_like(sel)], [pred], [gt])
    e = depth_metrics(
        torch.from_numpy(np.where(sel, pred, 0)).double(), torch.from_numpy(np.where(sel, gt, 0)).double(), 1e3
    )
    assert a["n"] == m["n_inside"] == e["depth_gt_pixels"]
    assert [a["mae"], a["abs_rel"], a["rmse"]] == pytest.approx([m["mae_in"], m["abs_rel_in"], m["rmse_in"]], rel=1e-12)
    assert [a["mae"], a["abs_rel"], a["rmse"]] == pytest.approx(
        [e["depth_mae"], e["depth_abs_rel"], e["depth_rmse"]], rel=1e-12
    )
