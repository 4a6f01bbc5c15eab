"""Scale-shift alignment: exact recovery, mis-specification, robustness, degenerate frames, vectorisation."""

from __future__ import annotations

import inspect
import json
import warnings

import cv2
import numpy as np
import pytest

from reliable_depth import alignment
from reliable_depth.alignment import align_scene, apply_fit, fit_frames
from reliable_depth.io import DataError, write_image, write_json, write_npy
from reliable_depth.prior import PRIORS_DIR, image_inputs


def synthetic(n_frames=4, shape=(40, 60), seed=0):
    rng = np.random.default_rng(seed)
    depths, anchors = [], []
    for _ in range(n_frames):
        d = rng.uniform(3, 60, shape)
        a = np.where(rng.random(shape) < 0.3, d, 0.0)
        depths.append(d)
        anchors.append(a)
    return depths, anchors


@pytest.mark.parametrize("space", ["depth", "disparity"])
def test_exact_recovery_of_known_scale_and_shift(space):
    depths, anchors = synthetic()
    truth = [(0.8, 1.5), (2.0, -0.4), (0.05, 3.0), (1.3, 0.0)]
    if space == "depth":  # r = (d - t) / s
        preds = [(d - t) / s for d, (s, t) in zip(depths, truth)]
        sense = "depth"
    else:  # 1/d = s r + t  ->  r = (1/d - t) / s
        truth = [(0.02, 0.01), (0.5, -0.001), (0.1, 0.002), (0.03, 0.0)]
        preds = [(1 / d - t) / s for d, (s, t) in zip(depths, truth)]
        sense = "disparity"
    fits = fit_frames(preds, anchors, space, "lsq", sense)
    for f, (s, t), p, d in zip(fits, truth, preds, depths):
        assert f.status == "ok"
        assert f.scale == pytest.approx(s, rel=1e-9) and f.shift == pytest.approx(t, rel=1e-6, abs=1e-12)
        assert np.allclose(apply_fit(p, f, space, 1e9), d, rtol=1e-5)


def test_disparity_data_fitted_in_depth_space_is_measurably_worse():
    depths, anchors = synthetic()
    preds = [0.7 / d + 0.01 for d in depths]  # what DA-V2 relative outputs: affine disparity
    errs = {}
    for space in ("disparity", "depth"):
        fits = fit_frames(preds, anchors, space, "lsq", "disparity")
        aligned = [apply_fit(p, f, space, 80.0) for p, f in zip(preds, fits)]
        errs[space] = np.mean([np.abs(a[an > 0] - an[an > 0]).mean() for a, an in zip(aligned, anchors)])
    assert errs["disparity"] < 1e-6
    assert errs["depth"] > 3.0  # metres: a linear fit to a hyperbola bends near and far structure


def test_robust_fit_survives_outliers_that_break_least_squares():
    depths, anchors = synthetic(n_frames=2, seed=1)
    rng = np.random.default_rng(3)
    preds = [(d - 2.0) / 1.5 for d in depths]
    corrupted = []
    for a in anchors:
        a = a.copy()
        idx = np.flatnonzero(a > 0)
        bad = rng.choice(idx, int(0.4 * len(idx)), replace=False)  # 40 % of anchors wrong
        a.flat[bad] = rng.uniform(0.5, 5.0, len(bad))  # e.g. a near occluder the camera does not see
        corrupted.append(a)
    lsq = fit_frames(preds, corrupted, "depth", "lsq", "depth")
    robust = fit_frames(preds, corrupted, "depth", "robust", "depth")
    for f_lsq, f_rob in zip(lsq, robust):
        assert abs(f_lsq.scale - 1.5) > 0.3  # plain least squares is pulled far off
        assert f_rob.scale == pytest.approx(1.5, rel=0.01) and f_rob.shift == pytest.approx(2.0, abs=0.1)


def test_degenerate_frames_are_flagged():
    depths, anchors = synthetic(n_frames=4)
    preds = [(d - 1.0) / 2.0 for d in depths]
    anchors[0] = np.zeros_like(anchors[0])
    anchors[0][5, 5] = 10.0  # a single anchor
    preds[1] = np.full_like(preds[1], 0.3)  # constant prediction
    preds[2] = -preds[2]  # a depth-like map that falls with depth: wrong sign
    fits = fit_frames(preds, anchors, "depth", "lsq", "depth")
    assert fits[0].status.startswith(f"fewer than {alignment.MIN_FIT_ANCHORS} anchors (1)")
    assert fits[1].status.startswith("constant prediction")
    assert fits[2].status.startswith("fit of the wrong sign")
    assert fits[3].status == "ok"
    for p, f in zip(preds[:3], fits[:3]):
        out = apply_fit(p, f, "depth", 80.0)
        assert np.isfinite(out).all() and not out.any()  # an all-invalid map, never NaN


def test_alignment_of_all_frames_is_vectorised():
    """No Python loop over pixels: the least-squares path runs on flat arrays with one bincount per sum."""
    source = inspect.getsource(alignment.lsq_fit_frames) + inspect.getsource(alignment.fit_frames)
    assert "bincount" in source
    assert "for u" not in source and "for px" not in source and "range(len(x))" not in source
    depths, anchors = synthetic(n_frames=60, shape=(100, 300))
    preds = [d * 0.5 for d in depths]
    import time

    t = time.perf_counter()
    fits = fit_frames(preds, anchors, "depth", "lsq", "depth")
    assert all(f.status == "ok" for f in fits)
    assert time.perf_counter() - t < 2.0  # 540k anchors; a per-pixel loop takes minutes


def make_scene_with_prior(tmp_path, preds, anchors, sense="depth"):
    """A scene with random images, anchor maps and a finished raw prior run keyed to those images."""
    scene = tmp_path / "scene"
    frames = []
    rng = np.random.default_rng(0)
    for i, (p, a) in enumerate(zip(preds, anchors)):
        stem = f"{i:06d}"
        write_image(scene / "images" / f"{stem}.png", rng.integers(0, 256, (*p.shape, 3), dtype=np.uint8))
        write_npy(scene / PRIORS_DIR / "synthetic" / f"{stem}.npy", p.astype(np.float32))
        write_npy(scene / "lidar_depth" / f"{stem}.npy", a.astype(np.float32))
        frames.append({"file_path": f"images/{stem}.png"})
    write_json(scene / "transforms.json", {"frames": frames})
    inputs = image_inputs(scene)
    write_json(
        scene / PRIORS_DIR / "synthetic" / "prior.json",
        {
            "backend": "precomputed",
            "checkpoint": "",
            "input_size": [],
            "sense": sense,
            "status": "complete",
            "frames": list(inputs),
            "inputs": inputs,
        },
    )
    return scene


def test_align_writes_maps_and_record(tmp_path):
    depths, anchors = synthetic(n_frames=3)
    preds = [(d - 1.0) / 2.0 for d in depths]
    preds[1] = np.full_like(preds[1], 0.5)
    scene = make_scene_with_prior(tmp_path, preds, anchors)
    rec = align_scene(scene)
    saved = json.loads((scene / "depth_prior" / "alignment.json").read_text())
    assert saved["frames"]["000001"]["status"].startswith("constant prediction")
    ok = saved["frames"]["000000"]
    assert set(ok) >= {"scale", "shift", "space", "fit", "n_anchors", "mae", "abs_rel", "rmse", "status"}
    assert ok["scale"] == pytest.approx(2.0) and ok["mae"] < 1e-4 and ok["space"] == "depth"
    assert saved["overall"]["frames_ok"] == 2 and rec["overall"]["frames_failed"] == 1
    aligned = np.load(scene / "depth_prior" / "000000.npy")
    assert aligned.dtype == np.float32 and aligned.max() <= 80.0
    assert np.allclose(aligned[depths[0] < 80], depths[0][depths[0] < 80], rtol=1e-5)
    assert not np.load(scene / "depth_prior" / "000001.npy").any()


def test_heldout_scoring_with_subsampled_anchors(tmp_path):
    depths, anchors = synthetic(n_frames=2)
    scene = make_scene_with_prior(tmp_path, [d / 3.0 for d in depths], anchors)
    rec = align_scene(scene, num_anchors=50, seed=1)
    f = rec["frames"]["000000"]
    assert f["n_anchors"] == 50 and f["heldout_mae"] == pytest.approx(0.0, abs=1e-3)


def test_sky_after_inversion_is_marked_invalid():
    from reliable_depth.alignment import FrameFit

    pred = np.array([[0.0, 1.0, 2.0]])
    out = apply_fit(pred, FrameFit(0.1, -0.05, "ok"), "disparity", 80.0)  # 1/d = 0.1 r - 0.05
    assert out[0, 0] == 0.0  # non-positive disparity: undefined, not a huge depth
    assert out[0, 1] == pytest.approx(20.0) and out[0, 2] == pytest.approx(1 / 0.15)


def test_clip_record_marks_the_pixels_cut_at_max_depth(tmp_path):
    depths, anchors = synthetic(n_frames=3)
    preds = [(d - 1.0) / 2.0 for d in depths]
    preds[2] = np.full_like(preds[2], 0.5)  # a failed frame: all-invalid map, nothing clipped
    scene = make_scene_with_prior(tmp_path, preds, anchors)
    rec = align_scene(scene, max_depth=30.0)
    total = 0
    for i, stem in enumerate(["000000", "000001", "000002"]):
        clipped = cv2.imread(str(scene / "depth_prior" / "clipped" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert clipped.dtype == np.uint8 and set(np.unique(clipped)) <= {0, 255}
        f = rec["frames"][stem]
        if f["status"] == "ok":
            expected = f["scale"] * preds[i].astype(np.float64) + f["shift"] >= 30.0  # the fitted depth, unclipped
            assert expected.any() and not expected.all()
        else:
            expected = np.zeros(preds[i].shape, bool)
        assert np.array_equal(clipped == 255, expected)
        aligned = np.load(scene / "depth_prior" / f"{stem}.npy")
        assert np.all(aligned[clipped == 255] == 30.0) and np.all(aligned[clipped == 0] < 30.0)
        assert f["clipped_fraction"] == pytest.approx(expected.mean())
        total += expected.sum()
    assert rec["overall"]["clipped_fraction"] == pytest.approx(total / (3 * preds[0].size))
    assert json.loads((scene / "depth_prior" / "alignment.json").read_text())["overall"]["clipped_dir"] == "clipped"


def test_a_prior_that_saturates_short_of_the_anchors_is_reported(tmp_path):
    """A disparity prior that flattens beyond 15 m (as PyDNet does on KITTI) fits with the far anchors beyond the
    aligned map's largest depth: the record counts them and alignment warns; an exact prior reports none."""
    depths, anchors = synthetic(n_frames=2)
    flat = make_scene_with_prior(tmp_path / "flat", [1.0 / np.minimum(d, 15.0) for d in depths], anchors, "disparity")
    with pytest.warns(UserWarning, match="beyond the aligned prior's largest depth"):
        rec = align_scene(flat, space="disparity")
    tops = [rec["frames"][f"{i:06d}"]["prior_max_depth"] for i in range(2)]
    assert all(t < 40 for t in tops)  # the fit cannot reach the anchors' 60 m (least squares lands near 29 m)
    far = sum(int((a[a > 0] > t * 1.001).sum()) for a, t in zip(anchors, tops))
    expected = far / sum(int((a > 0).sum()) for a in anchors)
    assert rec["overall"]["anchors_beyond_prior"] == pytest.approx(expected) and expected > 0.5

    exact = make_scene_with_prior(tmp_path / "exact", [1.0 / d for d in depths], anchors, "disparity")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rec = align_scene(exact, space="disparity")
    assert rec["overall"]["anchors_beyond_prior"] == 0.0


def test_bound_shift_lets_a_disparity_fit_reach_max_depth(tmp_path):
    """A disparity prior too curved for an affine fit (r = 1/d^2, near range stretched as PyDNet-KITTI's) gets a
    positive free shift that caps the map near 30 m though anchors reach 60 m; bounding the shift at 1/max_depth
    lifts the cap past 60 m. Data with a negative true shift (the bound inactive) align exactly as before."""
    depths, anchors = synthetic(n_frames=2)
    capped = [1.0 / d**2 for d in depths]
    free = fit_frames(capped, anchors, "disparity", "lsq", "disparity")
    bounded = fit_frames(capped, anchors, "disparity", "lsq", "disparity", max_shift=1 / 80)
    for fr, bo, p in zip(free, bounded, capped):
        assert fr.shift > 1 / 40 and bo.shift == pytest.approx(1 / 80) and bo.status == "ok"
        assert apply_fit(p, fr, "disparity", 80.0).max() < 40
        assert apply_fit(p, bo, "disparity", 80.0).max() > 60
    rob = fit_frames(capped, anchors, "disparity", "robust", "disparity", max_shift=1 / 80)
    assert all(f.shift <= 1 / 80 + 1e-12 and f.status == "ok" for f in rob)

    scene = make_scene_with_prior(tmp_path / "capped", capped, anchors, "disparity")
    with pytest.warns(UserWarning):
        plain = align_scene(scene, space="disparity", output="plain")
    rec = align_scene(scene, space="disparity", output="bounded", bound_shift=True)
    assert rec["overall"]["bound_shift"] is True
    top = [rec["frames"][k]["prior_max_depth"] for k in rec["frames"]]
    assert min(top) > max(plain["frames"][k]["prior_max_depth"] for k in plain["frames"])
    for space in ("depth", "disparity"):  # a depth-sense prior has no far cap from its shift either way
        sense = make_scene_with_prior(
            tmp_path / f"sense-{space}", capped, anchors, "depth" if space != "depth" else "disparity"
        )
        with pytest.raises(DataError, match="bound_shift bounds the shift of a disparity prior"):
            align_scene(sense, space=space, output="x", bound_shift=True)

    exact = [(1.0 / d + 0.01) / 2 for d in depths]  # t = -0.01 < 1/80: the bound is inactive
    same_free = fit_frames(exact, anchors, "disparity", "lsq", "disparity")
    same_bounded = fit_frames(exact, anchors, "disparity", "lsq", "disparity", max_shift=1 / 80)
    assert [(f.scale, f.shift) for f in same_free] == [(f.scale, f.shift) for f in same_bounded]


def test_beyond_reach_leaves_out_the_band_the_prior_cannot_reach(tmp_path):
    """A depth-sense prior that flattens at 15 m (anchors reach 60 m): with beyond_reach the flat band is written as 0
    (never supervised) and it holds the pixels truly beyond 15 m; without it they are supervised at about 15 m.
    An exact prior leaves nothing out."""
    depths, anchors = synthetic(n_frames=2)
    rng = np.random.default_rng(5)
    flat = [np.minimum(d, 15.0) + rng.normal(0, 0.05, d.shape) for d in depths]
    scene = make_scene_with_prior(tmp_path / "flat", flat, anchors, "depth")
    with pytest.warns(UserWarning):
        kept = align_scene(scene, space="depth", output="kept")
    with pytest.warns(UserWarning):
        rec = align_scene(scene, space="depth", output="left", beyond_reach=0.5)
    for i, d in enumerate(depths):
        stem = f"{i:06d}"
        full = np.load(scene / "kept" / f"{stem}.npy")
        left = np.load(scene / "left" / f"{stem}.npy")
        band = (left == 0) & (full > 0)
        frame = rec["frames"][stem]
        assert frame["reach_depth"] is not None and frame["left_out_fraction"] == pytest.approx(band.mean())
        assert band.mean() > 0.5  # 3-60 m uniform: about 3/4 of the scene lies beyond 15 m
        assert (d[band] > 14.0).mean() > 0.95 and (d[~band] < 15.5).mean() > 0.95
        assert np.array_equal(left[~band], full[~band])
        assert kept["frames"][stem].get("left_out_fraction") is None
    assert rec["overall"]["left_out_fraction"] > 0.5 and kept["overall"]["left_out_fraction"] == 0.0

    exact = make_scene_with_prior(tmp_path / "exact", depths, anchors, "depth")
    rec = align_scene(exact, space="depth", beyond_reach=0.5)
    assert rec["overall"]["left_out_fraction"] == 0.0
    with pytest.raises(DataError, match="beyond-reach must be a share"):
        align_scene(exact, space="depth", beyond_reach=1.5)


def test_alignment_record_names_the_network_and_the_fit(tmp_path):
    depths, anchors = synthetic(n_frames=2)
    scene = make_scene_with_prior(tmp_path, [d * 0.5 for d in depths], anchors, "depth")
    record = json.loads((scene / PRIORS_DIR / "synthetic" / "prior.json").read_text())
    record.update(model="net-a", checkpoint="/w/net-a.tflite", checkpoint_id="abc123")
    write_json(scene / PRIORS_DIR / "synthetic" / "prior.json", record)
    o = align_scene(scene, space="depth", fit="robust")["overall"]
    assert (o["prior_model"], o["prior_checkpoint"], o["prior_checkpoint_id"]) == ("net-a", "/w/net-a.tflite", "abc123")
    assert (o["space"], o["fit"], o["bound_shift"], o["beyond_reach"]) == ("depth", "robust", False, None)
