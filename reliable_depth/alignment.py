"""Step 1b of the method: per-image scale and shift of a relative map against sparse metric anchors.

depth space (the paper's eq. 1):      d = s * r + t
disparity space (right for DA-V2):    1 / d = s * r + t, then d = 1 / (s * r + t)

The least-squares fit is closed-form and vectorised over all frames at once (sums per frame via bincount).
The robust fit starts from a median/MAD match and refines with iteratively reweighted least squares (Tukey
biweight). Aligned maps are clipped to (0, max_depth] and written as float32 metres, 0 where the fit is undefined
(non-positive depth, or non-positive disparity after inversion, e.g. sky); OUTPUT/clipped/<stem>.png (255 = the fitted
depth reached max_depth and was cut there) records which pixels the clip changed. A frame needs MIN_FIT_ANCHORS
anchors for an ok fit; frames that fail keep an all-zero (invalid) map and say why in alignment.json.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import numpy as np

from reliable_depth.data.scene import CLIPPED_DIR, LIDAR_DIR
from reliable_depth.data.scene import DEFAULT_ALIGNED_DIR as ALIGNED_DIR
from reliable_depth.depth_metrics import depth_errors
from reliable_depth.io import DataError, ensure_writable_dir, json_number, read_depth, write_json, write_mask, write_npy
from reliable_depth.paper import MAX_DEPTH
from reliable_depth.prior import PRIORS_DIR, load_prior_record, prior_key, scene_images

Space = Literal["depth", "disparity"]
Fit = Literal["lsq", "robust"]
MIN_FIT_ANCHORS = 10
"""Fewest anchors a frame needs for an ok fit: with 2 or 3 a line fits them exactly (MAE 0) and says nothing."""


def check_fit_args(
    max_depth: float = MAX_DEPTH,
    num_anchors: Optional[int] = None,
    space: Optional[str] = None,
    fit: str = "lsq",
    flag: str = "--num-anchors",
) -> None:
    """DataError naming the flag for arguments no alignment can use (checked before anything is read or written)."""
    bad_number = isinstance(max_depth, bool) or not isinstance(max_depth, (int, float, np.number))
    if bad_number or not np.isfinite(max_depth) or max_depth <= 0:
        raise DataError(f"--max-depth must be a finite number of metres > 0, got {max_depth!r}")
    if num_anchors is not None:
        bad_int = isinstance(num_anchors, bool) or not isinstance(num_anchors, (int, np.integer))
        if bad_int or num_anchors < MIN_FIT_ANCHORS:
            raise DataError(
                f"{flag} must be an integer >= {MIN_FIT_ANCHORS} (the fewest anchors an ok fit needs), "
                f"got {num_anchors!r}"
            )
    if space is not None and space not in ("depth", "disparity"):
        raise DataError(f"--space must be depth or disparity, got {space!r}")
    if fit not in ("lsq", "robust"):
        raise DataError(f"--fit must be lsq or robust, got {fit!r}")


@dataclass
class FrameFit:
    scale: float
    shift: float
    status: str


def _to_target(depth: np.ndarray, space: Space) -> np.ndarray:
    return depth if space == "depth" else 1.0 / depth


def expected_sign(sense: str, space: Space) -> int:
    """Sign the scale must have: a disparity-like map fitted in depth space (or vice versa) falls as it rises."""
    return 1 if (sense == "disparity") == (space == "disparity") else -1


def lsq_fit_frames(
    x: np.ndarray,
    y: np.ndarray,
    frame: np.ndarray,
    n_frames: int,
    w: Optional[np.ndarray] = None,
    max_shift: Optional[float] = None,
):
    """Weighted least-squares (s, t) of y ~ s x + t for every frame at once.

    x, y, frame, w: flat arrays over all anchors of all frames (`frame` is each anchor's frame index).
    max_shift: t <= max_shift; where the free fit exceeds it, the constrained optimum (a convex quadratic under one
    linear bound) lies on the bound: t = max_shift, s = sum w x (y - t) / sum w x^2.
    Returns scale [F], shift [F], anchor count [F], and the weighted variance of x per frame [F].
    """
    w = np.ones_like(x) if w is None else w
    sw = np.bincount(frame, w, n_frames)
    sx = np.bincount(frame, w * x, n_frames)
    sy = np.bincount(frame, w * y, n_frames)
    sxx = np.bincount(frame, w * x * x, n_frames)
    sxy = np.bincount(frame, w * x * y, n_frames)
    n = np.bincount(frame, minlength=n_frames)
    with np.errstate(invalid="ignore", divide="ignore"):
        mx, my = sx / sw, sy / sw
        var = sxx / sw - mx * mx
        scale = (sxy / sw - mx * my) / var
        shift = my - scale * mx
        if max_shift is not None:
            over = shift > max_shift
            scale = np.where(over, (sxy - max_shift * sx) / sxx, scale)
            shift = np.where(over, max_shift, shift)
    return scale, shift, n, var


def robust_fit_frames(
    x,
    y,
    frame,
    n_frames,
    iterations: int = 10,
    c: float = 4.685,
    candidates: int = 256,
    sample: int = 4000,
    seed: int = 0,
    max_shift: Optional[float] = None,
):
    """Outlier-resistant (s, t) per frame: a least-median-of-squares start, then Tukey-biweight IRLS (every weighted
    least-squares step bounded by `max_shift` as in `lsq_fit_frames`).

    The start is the best of `candidates` lines through random anchor pairs, judged by the median absolute
    residual on a random `sample` of anchors (vectorised), so it holds up when a large share of anchors are wrong
    (moving objects, LiDAR-camera occlusion edges); least squares from there would not.
    """
    rng = np.random.default_rng(seed)
    order = np.argsort(frame, kind="stable")
    bounds = np.searchsorted(frame[order], np.arange(n_frames + 1))
    scale = np.full(n_frames, np.nan)
    shift = np.full(n_frames, np.nan)
    sigma = np.full(n_frames, np.nan)
    for f in range(n_frames):  # a few array operations per frame; anchors are never looped over
        idx = order[bounds[f] : bounds[f + 1]]
        if len(idx) < 2:
            continue
        xs, ys = x[idx], y[idx]
        pairs = rng.integers(0, len(idx), size=(candidates, 2))
        dx = xs[pairs[:, 0]] - xs[pairs[:, 1]]
        good = np.abs(dx) > 0
        if not good.any():
            continue
        s_c = (ys[pairs[good, 0]] - ys[pairs[good, 1]]) / dx[good]
        t_c = ys[pairs[good, 0]] - s_c * xs[pairs[good, 0]]
        if max_shift is not None:  # candidate lines through the bound: the median slope of (y - t) / x
            over = t_c > max_shift
            with np.errstate(invalid="ignore", divide="ignore"):
                s_c[over] = np.nanmedian((ys - max_shift) / np.where(xs != 0, xs, np.nan))
            t_c[over] = max_shift
        sub = rng.choice(len(idx), min(sample, len(idx)), replace=False)
        med = np.median(np.abs(ys[sub][None, :] - (s_c[:, None] * xs[sub][None, :] + t_c[:, None])), axis=1)
        best = int(np.argmin(med))
        scale[f], shift[f], sigma[f] = s_c[best], t_c[best], 1.4826 * med[best]
    for _ in range(iterations):
        res = y - (scale[frame] * x + shift[frame])
        u = res / (c * np.maximum(sigma[frame], 1e-12))
        w = np.nan_to_num(np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0))
        new_scale, new_shift, _, _ = lsq_fit_frames(x, y, frame, n_frames, w, max_shift)
        ok = np.isfinite(new_scale)
        scale[ok], shift[ok] = new_scale[ok], new_shift[ok]
        abs_res = np.abs(y - (scale[frame] * x + shift[frame]))
        inlier = w > 0
        # Residual scale from the current inliers (a weighted MAD would need a per-frame sort).
        cnt = np.bincount(frame, inlier, n_frames)
        mean_abs = np.bincount(frame, abs_res * inlier, n_frames) / np.maximum(cnt, 1)
        sigma = np.where(cnt > 1, 1.2533 * mean_abs, sigma)  # mean |e| of a Gaussian is sigma * sqrt(2 / pi)
    return scale, shift


def fit_frames(
    preds: List[np.ndarray],
    anchors: List[np.ndarray],
    space: Space,
    fit: Fit,
    sense: str,
    anchor_masks: Optional[List[np.ndarray]] = None,
    max_shift: Optional[float] = None,
) -> List[FrameFit]:
    """(s, t) per frame of relative maps `preds` against anchor depth maps (metres, 0 = none); `max_shift` bounds t
    (`align_scene`'s bound_shift)."""
    n = len(preds)
    masks = [a > 0 for a in anchors] if anchor_masks is None else anchor_masks
    xs = [p[m] for p, m in zip(preds, masks)]
    ys = [_to_target(a[m].astype(np.float64), space) for a, m in zip(anchors, masks)]
    frame = np.repeat(np.arange(n), [len(v) for v in xs])
    x = np.concatenate(xs).astype(np.float64) if n else np.zeros(0)
    y = np.concatenate(ys) if n else np.zeros(0)
    scale, shift, counts, var = lsq_fit_frames(x, y, frame, n)
    if max_shift is not None and fit == "lsq":
        scale, shift, _, _ = lsq_fit_frames(x, y, frame, n, max_shift=max_shift)
    if fit == "robust":
        scale, shift = robust_fit_frames(x, y, frame, n, max_shift=max_shift)
    non_finite = np.bincount(frame, ~np.isfinite(x), n).astype(int) if n else np.zeros(0, int)
    sign = expected_sign(sense, space)
    fits = []
    for f in range(n):
        spread = np.sqrt(max(var[f], 0.0)) if counts[f] and np.isfinite(var[f]) else 0.0
        level = np.abs(x[frame == f]).mean() if counts[f] else 0.0
        if counts[f] < MIN_FIT_ANCHORS:
            status = f"fewer than {MIN_FIT_ANCHORS} anchors ({counts[f]})"
        elif non_finite[f]:
            status = f"non-finite prior values (NaN or inf at {non_finite[f]} of {counts[f]} anchor pixels)"
        elif not np.isfinite(var[f]) or spread <= 1e-7 * max(level, 1e-12):
            status = "constant prediction over the anchors"
        elif not np.isfinite(scale[f]):
            status = "fit did not converge"
        elif np.sign(scale[f]) != sign:
            status = f"fit of the wrong sign (scale {scale[f]:.4g}, expected {'positive' if sign > 0 else 'negative'})"
        else:
            status = "ok"
        fits.append(FrameFit(float(scale[f]), float(shift[f]), status))
    return fits


def apply_fit(pred: np.ndarray, fit: FrameFit, space: Space, max_depth: float) -> np.ndarray:
    """Metric z-depth from a relative map; 0 where undefined, clipped to max_depth."""
    return align_and_clip(pred, fit, space, max_depth)[0]


def align_and_clip(pred: np.ndarray, fit: FrameFit, space: Space, max_depth: float) -> Tuple[np.ndarray, np.ndarray]:
    """(metric z-depth, clipped): depth as in `apply_fit`; clipped is True where the fitted depth reached
    max_depth and was cut there (sky and far structure), so a loss can tell a measured 80 m from a clipped one."""
    if fit.status != "ok":
        return np.zeros_like(pred, dtype=np.float32), np.zeros(pred.shape, bool)
    q = fit.scale * pred.astype(np.float64) + fit.shift
    with np.errstate(invalid="ignore"):
        valid = q > 0  # False at NaN: a non-finite raw value is an invalid pixel
    if space == "depth":
        depth = np.where(valid, q, 0.0)
    else:
        with np.errstate(divide="ignore"):
            depth = np.where(valid, 1.0 / np.where(valid, q, 1.0), 0.0)
    clipped = valid & (depth >= max_depth)
    return np.minimum(depth, max_depth).astype(np.float32), clipped


def error_stats(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> Dict[str, float]:
    """MAE, AbsRel, RMSE (m) over `mask` pixels where the prediction is defined; counts too."""
    m = mask & (pred > 0)
    return {**depth_errors(pred[m].astype(np.float64) - gt[m], gt[m]), "n": int(m.sum())}


def _json_stats(stats: Dict[str, float]) -> Dict:
    """Error stats as a record writes them: None where undefined (no scored pixel)."""
    return {k: v if k == "n" else json_number(v) for k, v in stats.items()}


def pooled(stats: List[Dict[str, float]]) -> Dict[str, float]:
    """Pixel-weighted overall MAE / AbsRel / RMSE from per-frame stats."""
    n = np.array([s["n"] for s in stats], float)
    if n.sum() == 0:
        return {"mae": float("nan"), "abs_rel": float("nan"), "rmse": float("nan"), "n": 0}
    w = n / n.sum()
    ok = n > 0
    mae = float(sum(s["mae"] * wi for s, wi, o in zip(stats, w, ok) if o))
    rel = float(sum(s["abs_rel"] * wi for s, wi, o in zip(stats, w, ok) if o))
    rmse = float(np.sqrt(sum(s["rmse"] ** 2 * wi for s, wi, o in zip(stats, w, ok) if o)))
    return {"mae": mae, "abs_rel": rel, "rmse": rmse, "n": int(n.sum())}


def subsample_anchors(anchor: np.ndarray, count: Optional[int], rng: np.random.Generator) -> np.ndarray:
    """Boolean mask of `count` random valid anchor pixels (all of them when count is None or larger)."""
    valid = anchor > 0
    if count is None or valid.sum() <= count:
        return valid
    idx = np.flatnonzero(valid)
    keep = np.zeros(valid.size, bool)
    keep[rng.choice(idx, count, replace=False)] = True
    return keep.reshape(valid.shape)


def load_anchors(scene: Path, stems: List[str], source: str = LIDAR_DIR) -> List[np.ndarray]:
    """Anchor depth maps (metres, 0 = none); a NaN, inf or negative value is a DataError naming the file."""
    folder = Path(scene) / source
    if not folder.is_dir():
        raise DataError(f"{folder}: anchor depth folder not found (prepare-kitti writes lidar_depth/)")
    anchors = []
    for s in stems:
        path = folder / f"{s}.npy"
        a = read_depth(path)
        bad = ~np.isfinite(a) | (a < 0)
        if bad.any():
            raise DataError(f"{path}: {int(bad.sum())} anchor values are NaN, inf or negative (0 marks no anchor)")
        anchors.append(a)
    return anchors


def load_prior_maps(scene: Path, prior: Optional[str]) -> Tuple[str, Dict, List[str], List[np.ndarray]]:
    """The raw maps of a prior run (the only one when `prior` is None), in the scene's image order."""
    root = Path(scene) / PRIORS_DIR
    names = sorted(p.name for p in root.glob("*") if (p / "prior.json").exists()) if root.is_dir() else []
    if prior is None:
        if not names:
            raise DataError(f"{root}: no prior runs; run `reliable-depth prior` first")
        if len(names) > 1:
            raise DataError(f"{root}: several prior runs {names}; pass --prior NAME")
        prior = names[0]
    folder = root / prior
    # Refuses an unfinished run and maps whose images changed since (a scene re-prepared into the same folder).
    record = {**load_prior_record(folder), "prior_key": prior_key(scene, prior)}
    stems = [p.stem for p in scene_images(scene)]
    maps = []
    for s in stems:
        path = folder / f"{s}.npy"
        if not path.exists():
            raise DataError(f"{path}: raw prior map missing; rerun `reliable-depth prior`")
        maps.append(read_depth(path))  # a 2-D float map or a DataError naming it
    return prior, record, stems, maps


def load_inputs(scene: Path, prior: Optional[str], space: Optional[Space], anchors_dir: str):
    """Raw maps, their record, the fit space (default from the prior's sense) and same-sized anchor maps.

    Returns (prior name, record, space, stems, maps, anchors).
    """
    name, record, stems, maps = load_prior_maps(scene, prior)
    space = space or ("disparity" if record["sense"] == "disparity" else "depth")
    anchors = load_anchors(scene, stems, anchors_dir)
    for s, m, a in zip(stems, maps, anchors):
        if m.shape != a.shape:
            raise DataError(
                f"{Path(scene) / anchors_dir / (s + '.npy')}: anchors {a.shape[::-1]} vs prior {m.shape[::-1]}"
            )
    return name, record, space, stems, maps, anchors


SATURATION_WARN = 0.05
"""align_scene warns when more than this share of the anchors lies beyond the aligned prior's largest depth."""


def far_band(
    aligned: np.ndarray, anchor: np.ndarray, max_depth: float, share: float
) -> Tuple[Optional[float], np.ndarray]:
    """(reach, band): the far band of an aligned map that stands for depths the prior cannot reach.

    An anchor (within max_depth) is beyond the prior when its depth exceeds the map's largest depth. Going from the
    farthest aligned anchor inwards, `reach` is the nearest aligned depth z such that, of the anchors aligned at z or
    farther (at least MIN_FIT_ANCHORS of them), more than `share` lie beyond; `band` is every pixel aligned at or
    beyond `reach`. (None, all False) when no such z exists, e.g. a prior that reaches its anchors' range.
    """
    top = float(aligned.max())
    m = (anchor > 0) & (anchor <= max_depth) & (aligned > 0)
    z, lidar = aligned[m], anchor[m]
    if top <= 0 or z.size < MIN_FIT_ANCHORS:
        return None, np.zeros(aligned.shape, bool)
    order = np.argsort(-z, kind="stable")
    beyond = lidar[order] > top * (1 + 1e-3)
    k = np.arange(1, z.size + 1)
    ok = (np.cumsum(beyond) / k > share) & (k >= MIN_FIT_ANCHORS)
    if not ok.any():
        return None, np.zeros(aligned.shape, bool)
    reach = float(z[order][np.flatnonzero(ok)[-1]])
    return reach, aligned >= reach


def align_scene(
    scene: Path,
    prior: Optional[str] = None,
    space: Optional[Space] = None,
    fit: Fit = "lsq",
    max_depth: float = MAX_DEPTH,
    num_anchors: Optional[int] = None,
    seed: int = 0,
    output: str = ALIGNED_DIR,
    anchors_dir: str = LIDAR_DIR,
    bound_shift: bool = False,
    beyond_reach: Optional[float] = None,
) -> Dict:
    """Align every raw map of a scene and write SCENE/OUTPUT/<stem>.npy plus alignment.json; returns the record.

    bound_shift (disparity space): the shift is bounded at 1/max_depth, so the shift alone never caps the depth short
    of max_depth (a free fit's positive t caps it at 1/t). beyond_reach (a share in (0, 1)): the far band of each
    frame whose anchors lie mostly beyond the map's largest depth (`far_band`) is written as 0, never supervised;
    alignment.json records each frame's `reach_depth` and `left_out_fraction`.

    With `num_anchors`, each frame is fitted on that many random anchors and also scored on the held-out rest.
    Every frame also gets OUTPUT/clipped/<stem>.png (uint8, 255 where the fitted depth reached max_depth and was
    clipped); alignment.json counts the clipped share per frame and overall. Arguments are checked first.
    """
    t0 = time.perf_counter()
    scene = Path(scene)
    name, record, space, stems, maps, anchors = _checked_inputs(
        scene, prior, space, fit, max_depth, num_anchors, output, anchors_dir, bound_shift, beyond_reach
    )
    out = ensure_writable_dir(scene / output, "aligned prior folder")
    ensure_writable_dir(out / CLIPPED_DIR, "clip record folder")
    rng = np.random.default_rng(seed)
    fit_masks = [subsample_anchors(a, num_anchors, rng) for a in anchors]
    max_shift = 1.0 / max_depth if bound_shift else None
    fits = fit_frames(maps, anchors, space, fit, record["sense"], fit_masks, max_shift)
    frames, fit_stats, held_stats = {}, [], []
    counts = dict.fromkeys(("clipped", "pixels", "far", "anchors", "left"), 0)
    for s, m, a, fm, ff in zip(stems, maps, anchors, fit_masks, fits):
        entry, st, held, frame_counts = _align_frame(
            out, s, m, a, fm, ff, space, fit, max_depth, beyond_reach, num_anchors is not None
        )
        for k, v in frame_counts.items():
            counts[k] += v
        if held is not None:
            held_stats.append(held)
        frames[s] = entry
        fit_stats.append(st)
    ok = [f for f in frames.values() if f["status"] == "ok"]
    overall = {
        "prior": name,
        "prior_key": record["prior_key"],
        "backend": record["backend"],
        "sense": record["sense"],
        "space": space,
        "fit": fit,
        "max_depth": max_depth,
        "bound_shift": bound_shift,
        "beyond_reach": beyond_reach,
        **{f"prior_{k}": record.get(k) for k in ("model", "checkpoint", "checkpoint_id")},
        "num_anchors": num_anchors,
        "min_fit_anchors": MIN_FIT_ANCHORS,
        "seed": seed,
        "frames_ok": len(ok),
        "frames_failed": len(frames) - len(ok),
        **{k: json_number(v) if k != "n" else v for k, v in pooled(fit_stats).items()},
        "clipped_fraction": counts["clipped"] / counts["pixels"] if counts["pixels"] else 0.0,
        "clipped_dir": CLIPPED_DIR,
        "anchors_beyond_prior": counts["far"] / counts["anchors"] if counts["anchors"] else 0.0,
        "left_out_fraction": counts["left"] / counts["pixels"] if counts["pixels"] else 0.0,
    }
    if overall["anchors_beyond_prior"] > SATURATION_WARN:
        _warn_beyond_prior(out / "alignment.json", overall["anchors_beyond_prior"], ok, space, fit)
    if num_anchors is not None:
        overall.update({f"heldout_{k}": json_number(v) if k != "n" else v for k, v in pooled(held_stats).items()})
    overall["seconds"] = time.perf_counter() - t0
    result = {"frames": frames, "overall": overall}
    write_json(out / "alignment.json", result)
    return result


def _checked_inputs(scene, prior, space, fit, max_depth, num_anchors, output, anchors_dir, bound_shift, beyond_reach):
    """align_scene's arguments checked and its inputs loaded, so a bad setting stops before anything is written."""
    check_fit_args(max_depth, num_anchors, space, fit)
    if Path(output) == Path(anchors_dir):
        raise DataError(f"--output {output}: would overwrite the anchors it is fitted to")
    if beyond_reach is not None and not (isinstance(beyond_reach, float) and 0 < beyond_reach < 1):
        raise DataError(f"--beyond-reach must be a share in (0, 1), got {beyond_reach!r}")
    name, record, space, stems, maps, anchors = load_inputs(scene, prior, space, anchors_dir)
    if bound_shift and (space, record["sense"]) != ("disparity", "disparity"):
        # a depth-like map fitted in disparity has a negative scale: its shift is the near end, not a far cap
        raise DataError(
            f"{scene}: bound_shift bounds the shift of a disparity prior fitted in disparity space; this is a "
            f"{record['sense']} prior fitted in {space} space"
        )
    return name, record, space, stems, maps, anchors


def _align_frame(
    out: Path, stem: str, raw, a, fm, ff: FrameFit, space, fit, max_depth, beyond_reach, held_out: bool
) -> Tuple[Dict, Dict, Optional[Dict], Dict[str, int]]:
    """One frame (raw map, anchors a, fit mask fm, its fit ff) aligned and written: its alignment.json entry, fit and
    held-out error stats, and the counts the overall record pools."""
    aligned, clipped = align_and_clip(raw, ff, space, max_depth)
    # the far range is measured on the whole fitted map, before any band is left out
    far = a[(a > 0) & (a <= max_depth)]
    top = float(aligned.max()) if ff.status == "ok" else 0.0
    reach, band = far_band(aligned, a, max_depth, beyond_reach) if beyond_reach and top > 0 else (None, None)
    left = 0
    if band is not None:
        aligned, clipped = np.where(band, 0.0, aligned).astype(np.float32), clipped & ~band
        left = int(band.sum())
    write_npy(out / f"{stem}.npy", aligned)
    write_mask(out / CLIPPED_DIR / f"{stem}.png", clipped)
    st = error_stats(aligned, a, fm) if ff.status == "ok" else error_stats(aligned, a, np.zeros_like(fm))
    entry = {
        "scale": json_number(ff.scale),
        "shift": json_number(ff.shift),
        "space": space,
        "fit": fit,
        "n_anchors": int(fm.sum()),
    }
    entry.update({k: json_number(st[k]) for k in ("mae", "abs_rel", "rmse")})
    entry["clipped_fraction"] = float(clipped.mean())
    # A fit can cap the depth below the anchors' range (disparity space with a positive shift: z <= 1/t), so
    # the far field and sky are supervised at the cap; the share of anchors (within max_depth: beyond it the
    # clip is meant) beyond the map's largest depth says how much of the scene that is.
    entry["prior_max_depth"] = top
    if beyond_reach is not None:
        entry["reach_depth"] = reach
        entry["left_out_fraction"] = float(band.mean()) if band is not None else 0.0
    beyond = int((far > top * (1 + 1e-3)).sum()) if top > 0 else 0
    entry["anchors_beyond_prior"] = beyond / far.size if far.size else 0.0
    entry["status"] = ff.status
    held = None
    if held_out:
        held = error_stats(aligned, a, (a > 0) & ~fm) if ff.status == "ok" else st
        entry.update({f"heldout_{k}": json_number(held[k]) for k in ("mae", "abs_rel", "rmse")})
    counts = {"clipped": int(clipped.sum()), "pixels": clipped.size, "far": beyond, "anchors": far.size, "left": left}
    return entry, st, held, counts


def _warn_beyond_prior(record: Path, share: float, ok: List[Dict], space: str, fit: str) -> None:
    """Say, naming the record, that the prior cannot reach much of the scene: its far field is supervised too near."""
    tops = [f["prior_max_depth"] for f in ok]
    warnings.warn(
        f"{record}: {100 * share:.1f} % of the anchors lie beyond the "
        f"aligned prior's largest depth ({min(tops):.1f}-{max(tops):.1f} m per frame, {space}/{fit} fit): far "
        "structure and sky are supervised at that depth, not at their own (docs/study.md, the prior's far range)",
        stacklevel=3,  # names align_scene's caller, the code that asked for this alignment
    )


PROVENANCE_KEYS = tuple(
    "prior prior_key backend prior_model prior_checkpoint prior_checkpoint_id sense space fit max_depth bound_shift "
    "beyond_reach mae abs_rel anchors_beyond_prior left_out_fraction".split()
)
"""What a result records about its prior: the network (name, checkpoint and its content hash) and the fit."""


def provenance(alignment: Dict) -> Dict:
    """The PROVENANCE_KEYS of an alignment.json record (None where an older record lacks one)."""
    return {k: alignment["overall"].get(k) for k in PROVENANCE_KEYS}


DENSITY_COUNTS: Tuple[Optional[int], ...] = (None, 5000, 500, 100, 50, 20)


def anchor_density(
    scene: Path,
    prior: Optional[str] = None,
    space: Optional[Space] = None,
    fit: Fit = "lsq",
    counts: Tuple[Optional[int], ...] = DENSITY_COUNTS,
    seeds: Tuple[int, ...] = (0, 1, 2),
    max_depth: float = MAX_DEPTH,
    anchors_dir: str = LIDAR_DIR,
) -> List[Dict]:
    """The paper's anchor-density table: fit on N random anchors per frame, score MAE on all valid LiDAR pixels."""
    check_fit_args(max_depth, None, space, fit)
    for c in counts:
        check_fit_args(max_depth, c, space, fit, flag="anchor count")
    if not seeds:
        raise DataError("--seeds: need at least one seed")
    _, record, space, stems, maps, anchors = load_inputs(scene, prior, space, anchors_dir)
    rows = []
    for count in counts:
        per_seed = []
        for seed in seeds if count is not None else seeds[:1]:
            rng = np.random.default_rng(seed)
            masks = [subsample_anchors(a, count, rng) for a in anchors]
            fits = fit_frames(maps, anchors, space, fit, record["sense"], masks)
            stats = [error_stats(apply_fit(m, f, space, max_depth), a, a > 0) for m, f, a in zip(maps, fits, anchors)]
            ok = [s for s, f in zip(stats, fits) if f.status == "ok"]
            per_seed.append((pooled(ok)["mae"], sum(f.status != "ok" for f in fits)))
        anchors_per_frame = np.mean(
            [a.astype(bool).sum() if count is None else min(count, (a > 0).sum()) for a in anchors]
        )
        maes = np.array([p[0] for p in per_seed])
        rows.append(
            {
                "anchors": "all" if count is None else count,
                "mean_anchors_per_frame": float(anchors_per_frame),
                "mae": json_number(maes.mean()),
                "mae_std": json_number(maes.std() if len(maes) > 1 else 0.0),
                "seeds": len(per_seed),
                "failed_frames": int(max(p[1] for p in per_seed)),
            }
        )
    return rows


def prior_quality(
    scene: Path,
    prior: Optional[str] = None,
    space: Optional[Space] = None,
    fit: Fit = "lsq",
    holdout: float = 0.2,
    seed: int = 0,
    max_depth: float = MAX_DEPTH,
    anchors_dir: str = LIDAR_DIR,
) -> Dict:
    """Aligned-prior error vs LiDAR per frame: fitted on all anchors (scored on them), and fitted on a random
    (1 - holdout) share and scored on the held-out rest, so scoring on fitted pixels cannot flatter it.

    Returns {"frames": [...], "overall": {...}, "maps": [...], "anchors": [...], "stems": [...]}.
    """
    check_fit_args(max_depth, None, space, fit)
    if isinstance(holdout, bool) or not isinstance(holdout, (int, float)) or not 0 < holdout < 1:
        raise DataError(f"--holdout must be a share in (0, 1), got {holdout!r}")
    name, record, space, stems, maps, anchors = load_inputs(scene, prior, space, anchors_dir)
    rng = np.random.default_rng(seed)
    fit_masks = [(a > 0) & (rng.random(a.shape) >= holdout) for a in anchors]
    fits_all = fit_frames(maps, anchors, space, fit, record["sense"])
    fits_held = fit_frames(maps, anchors, space, fit, record["sense"], fit_masks)
    rows, all_stats, held_stats, aligned_maps = [], [], [], []
    for s, m, a, fm, fa, fh in zip(stems, maps, anchors, fit_masks, fits_all, fits_held):
        aligned = apply_fit(m, fa, space, max_depth)
        st = error_stats(aligned, a, a > 0) if fa.status == "ok" else error_stats(aligned, a, a < 0)
        ht = error_stats(apply_fit(m, fh, space, max_depth), a, (a > 0) & ~fm)
        rows.append(
            {
                "frame": s,
                "status": fa.status,
                "n_anchors": int((a > 0).sum()),
                **_json_stats(st),
                **{f"heldout_{k}": v for k, v in _json_stats(ht).items()},
            }
        )
        all_stats.append(st)
        held_stats.append(ht)
        aligned_maps.append(aligned)
    overall = {
        "prior": name,
        "backend": record["backend"],
        "sense": record["sense"],
        "space": space,
        "fit": fit,
        "holdout": holdout,
        **_json_stats(pooled(all_stats)),
        **{f"heldout_{k}": v for k, v in _json_stats(pooled(held_stats)).items()},
    }
    return {"frames": rows, "overall": overall, "maps": aligned_maps, "anchors": anchors, "stems": stems}
