"""Mask building from an RGB-only checkpoint trained here, and the mask-validation statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from test_splatfacto_masked import make_trainer

from reliable_depth.alignment import align_scene
from reliable_depth.io import read_mask
from reliable_depth.masks import build_mask, split_stats, validate_masks
from reliable_depth.prior import PyDNetBackend, run_prior


@pytest.fixture(scope="module")
def rgb_run(scene, tmp_path_factory):
    """A 60-step RGB-only (lambda = 0) splatfacto-masked run on the bundled frames, with an aligned prior."""
    run_prior(scene, PyDNetBackend(), name="pydnet-masks")
    align_scene(scene, prior="pydnet-masks")
    trainer = make_trainer(scene, tmp_path_factory.mktemp("rgb"), 60, depth_lambda=0.0, num_downscales=0)
    trainer.train()  # saves the final checkpoint
    trainer.config.save_config()
    return trainer.config.get_base_dir() / "config.yml"


def test_fractions_move_monotonically_with_tau(scene, rgb_run):
    fractions = [build_mask(rgb_run, tau, f"t{tau}")["overall_fraction"] for tau in (0.05, 0.14, 0.18, 0.22, 1.0)]
    assert all(a <= b for a, b in zip(fractions, fractions[1:])) and fractions[0] < fractions[-2]
    meta = build_mask(rgb_run, 1.0, "global")
    assert meta["overall_fraction"] == 1.0
    assert all(read_mask(scene / "masks" / "global" / f"{s}.png").all() for s in meta["frames"])
    errors = np.load(scene / "masks" / "global" / "errors" / f"{next(iter(meta['frames']))}.npy")
    assert errors.min() >= 0 and errors.max() <= 1  # e = mean over RGB of |I_hat - I| in [0, 1]


def test_low_mask_is_the_error_threshold(scene, rgb_run):
    meta = build_mask(rgb_run, 0.18, "low")
    for stem in meta["frames"]:
        e = np.load(scene / "masks" / "low" / "errors" / f"{stem}.npy")
        assert np.array_equal(read_mask(scene / "masks" / "low" / f"{stem}.png"), e < 0.18)


def test_high_and_random_match_the_pixel_count_per_frame(scene, rgb_run):
    low = build_mask(rgb_run, 0.18, "low")
    high = build_mask(rgb_run, 0.18, "high", kind="high")
    rand = build_mask(rgb_run, 0.18, "rand1", kind="random", seed=1)
    rand_again = build_mask(rgb_run, 0.18, "rand1b", kind="random", seed=1)
    rand2 = build_mask(rgb_run, 0.18, "rand2", kind="random", seed=2)
    for stem in low["frames"]:
        m_low = read_mask(scene / "masks" / "low" / f"{stem}.png")
        m_high = read_mask(scene / "masks" / "high" / f"{stem}.png")
        m_rand = read_mask(scene / "masks" / "rand1" / f"{stem}.png")
        assert m_low.sum() == m_high.sum() == m_rand.sum()
        e = np.load(scene / "masks" / "low" / "errors" / f"{stem}.npy")
        if 0 < m_high.sum() < m_high.size:
            assert e[m_high].min() >= e[~m_high].max()  # the highest errors
        assert np.array_equal(m_rand, read_mask(scene / "masks" / "rand1b" / f"{stem}.png"))  # reproducible
    assert rand["overall_fraction"] == high["overall_fraction"] == low["overall_fraction"] == rand2["overall_fraction"]
    assert rand_again["frames"] == rand["frames"]


def test_dim_proxy_matches_the_target_fraction(scene, rgb_run):
    low = build_mask(rgb_run, 0.18, "low")
    dim = build_mask(rgb_run, 0.18, "dim", kind="dim", prior_dir="depth_prior")
    assert dim["overall_fraction"] == pytest.approx(low["overall_fraction"], abs=1e-4)
    assert dim["epsilon_m"] > 0


def test_validation_runs_on_test_views(scene, rgb_run):
    build_mask(rgb_run, 0.18, "low")
    result = validate_masks(scene, "low", split="test", taus=(0.14, 0.18, 1.0))
    assert result["frames"] == 3 and [r["tau"] for r in result["taus"]] == [0.14, 0.18, 1.0]
    assert result["taus"][-1]["n_outside"] == 0 and result["taus"][-1]["mask_fraction"] == 1.0
    assert result["dim_comparison"][0]["fraction"] == pytest.approx(result["dim_comparison"][1]["fraction"], abs=1e-3)


def test_statistics_agree_with_scipy_on_hand_made_samples():
    rng = np.random.default_rng(0)
    lidar = [np.full((4, 5), 10.0), np.full((4, 5), 20.0), np.full((4, 5), 5.0)]
    prior, masks = [], []
    for g in lidar:
        p = g + rng.normal(0, 1, g.shape)
        m = np.zeros(g.shape, bool)
        m[:, :3] = True
        p[~m] += rng.normal(0, 3, (~m).sum())  # worse outside the mask
        prior.append(p)
        masks.append(m)
    lidar[0][0, 0] = 0.0  # no return: excluded
    out = split_stats(masks, prior, lidar)
    inside = np.concatenate([np.abs(p - g)[m & (g > 0)] for p, g, m in zip(prior, lidar, masks)])
    outside = np.concatenate([np.abs(p - g)[~m & (g > 0)] for p, g, m in zip(prior, lidar, masks)])
    assert out["n_inside"] == len(inside) == 35 and out["n_outside"] == len(outside) == 24
    assert out["mae_in"] == pytest.approx(inside.mean()) and out["ratio"] == pytest.approx(
        outside.mean() / inside.mean()
    )
    assert out["mann_whitney_p"] == pytest.approx(stats.mannwhitneyu(inside, outside).pvalue)
    assert out["welch_p"] == pytest.approx(stats.ttest_ind(inside, outside, equal_var=False).pvalue)
    f_in = [np.abs(p - g)[m & (g > 0)].mean() for p, g, m in zip(prior, lidar, masks)]
    f_out = [np.abs(p - g)[~m & (g > 0)].mean() for p, g, m in zip(prior, lidar, masks)]
    assert out["paired_t_p"] == pytest.approx(stats.ttest_rel(f_in, f_out).pvalue)
    assert out["wilcoxon_p"] == pytest.approx(stats.wilcoxon(f_in, f_out).pvalue)
    sd = np.sqrt((34 * inside.var(ddof=1) + 23 * outside.var(ddof=1)) / 57)
    assert out["cohens_d"] == pytest.approx((outside.mean() - inside.mean()) / sd)


def test_mask_record_works_from_any_directory(scene, rgb_run, tmp_path, monkeypatch):
    """mask.json stores its paths relative to its own folder, so a mask built with a relative --load-config
    validates (and renders the test views through that config) from another working directory."""
    import json
    import os
    import shutil
    from pathlib import Path

    from reliable_depth.masks import mask_record

    monkeypatch.chdir(rgb_run.parent.parent)
    build_mask(Path(rgb_run.parent.name) / "config.yml", 0.18, "relpaths")
    folder = scene / "masks" / "relpaths"
    saved = json.loads((folder / "mask.json").read_text())
    for key in ("config", "checkpoint", "renders"):
        assert not os.path.isabs(saved[key]) and (folder / saved[key]).exists()
    monkeypatch.chdir(tmp_path)
    record = mask_record(scene, "relpaths")
    assert Path(record["config"]).samefile(rgb_run)
    shutil.rmtree(Path(record["renders"]) / "test", ignore_errors=True)  # force a render through the config
    result = validate_masks(scene, "relpaths", split="test", taus=(0.18, 1.0))
    assert result["frames"] == 3
    full = result["taus"][-1]
    assert full["n_outside"] == 0 and full["ratio"] is None and full["welch_p"] is None  # n/a, not NaN
    json.dumps(result, allow_nan=False)
