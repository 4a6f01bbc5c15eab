"""The figures (PNG) of the reports: the prior's scatter against LiDAR and its depth panels; the experiment report's
PSNR vs lambda per tau, PSNR heat map over (tau, lambda), qualitative grid of one test view, and mask overlays."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np

from reliable_depth.data.scene import MASKS_DIR
from reliable_depth.io import atomic_path
from reliable_depth.paper import MAX_DEPTH
from reliable_depth.results import aggregate, same


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    pyplot().close(fig)


def depth_scatter(pred: np.ndarray, gt: np.ndarray, path: Path, title: str, max_depth: float = MAX_DEPTH) -> None:
    """2-D histogram of prior vs LiDAR depth over all valid pixels, with the identity line."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.hist2d(gt, pred, bins=120, range=[[0, max_depth], [0, max_depth]], cmap="magma", cmin=1, norm="log")
    ax.plot([0, max_depth], [0, max_depth], "c--", lw=1)
    ax.set_xlabel("LiDAR depth (m)")
    ax.set_ylabel("aligned prior depth (m)")
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)


def depth_panels(
    images: List[np.ndarray],
    lidar: List[np.ndarray],
    prior: List[np.ndarray],
    names,
    path: Path,
    max_depth: float = MAX_DEPTH,
) -> None:
    """Rows of image | LiDAR depth | aligned prior, one colour scale (inverse depth, near = bright)."""
    plt = pyplot()
    n = len(images)
    fig, axes = plt.subplots(n, 3, figsize=(15, 1.6 * n + 0.6), squeeze=False)
    for i in range(n):
        axes[i, 0].imshow(images[i])
        lid = np.where(lidar[i] > 0, 1.0 / np.maximum(lidar[i], 1e-3), np.nan)
        axes[i, 1].imshow(np.zeros_like(lidar[i]), cmap="gray", vmin=0, vmax=1)
        axes[i, 1].imshow(lid, cmap="turbo", vmin=1 / max_depth, vmax=0.25, interpolation="nearest")
        pri = np.where(prior[i] > 0, 1.0 / np.maximum(prior[i], 1e-3), np.nan)
        axes[i, 2].imshow(pri, cmap="turbo", vmin=1 / max_depth, vmax=0.25)
        axes[i, 0].set_ylabel(names[i], fontsize=8)
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax, t in zip(axes[0], ["image", "LiDAR (1/d)", "aligned prior (1/d)"]):
        ax.set_title(t, fontsize=9)
    save_figure(fig, path)


def _grid(results, scene, method):
    rs = [r for r in results if r["scene"] == scene and r["method"] == method and r.get("mask_kind") == "low"]
    taus = sorted({r["tau"] for r in rs})
    lams = sorted({r["lambda"] for r in rs})
    return rs, taus, lams


def psnr_vs_lambda(results, scene, method, path: Path) -> None:
    rs, taus, lams = _grid(results, scene, method)
    if not rs:
        return
    plt = pyplot()
    rgb = aggregate([r for r in results if r["scene"] == scene and r["method"] == method], mask_kind=None)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for tau in taus:
        pts = [(lam, aggregate(rs, tau=tau, **{"lambda": lam})) for lam in lams]
        pts = [(0.0, rgb)] * (rgb is not None) + [(lam, a) for lam, a in pts if a and a["psnr"] is not None]
        if pts:
            ax.plot(
                [p[0] for p in pts], [p[1]["psnr"] for p in pts], "o-", label="global" if tau >= 1 else f"tau={tau:g}"
            )
    ax.set_xlabel("depth loss weight lambda")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title(f"{scene} / {method}", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def psnr_heatmap(results, scene, method, path: Path) -> None:
    rs, taus, lams = _grid(results, scene, method)
    if not rs:
        return
    plt = pyplot()
    grid = np.full((len(lams), len(taus)), np.nan)
    for i, lam in enumerate(lams):
        for j, tau in enumerate(taus):
            a = aggregate(rs, tau=tau, **{"lambda": lam})
            if a and a["psnr"] is not None:
                grid[i, j] = a["psnr"]
    fig, ax = plt.subplots(figsize=(1.2 * len(taus) + 2, 0.8 * len(lams) + 1.5))
    im = ax.imshow(grid, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(taus)), ["global" if t >= 1 else f"{t:g}" for t in taus])
    ax.set_yticks(range(len(lams)), [f"{lam:g}" for lam in lams])
    ax.set_xlabel("tau")
    ax.set_ylabel("lambda")
    for i in range(len(lams)):
        for j in range(len(taus)):
            ax.text(
                j,
                i,
                f"{grid[i, j]:.2f}" if np.isfinite(grid[i, j]) else "n/a",
                ha="center",
                va="center",
                color="w",
                fontsize=8,
            )
    fig.colorbar(im, ax=ax, label="PSNR (dB)")
    ax.set_title(f"{scene} / {method}", fontsize=9)
    save_figure(fig, path)


def _eval_image(run: Path, view: int = 0) -> Optional[np.ndarray]:
    """ns-eval's eval_img_XXXX.png is ground truth | render side by side."""
    import cv2

    path = Path(run) / "eval_images" / f"eval_img_{view:04d}.png"
    img = cv2.imread(str(path))
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def qualitative_grid(results, scene, method, path: Path, view: int = 0) -> None:
    """Renders of one test view over (lambda rows) x (tau columns), next to RGB-only and ground truth."""
    rs, taus, lams = _grid(results, scene, method)
    rgb_runs = [r for r in results if r["scene"] == scene and r["method"] == method and r.get("mask_kind") is None]
    if not rs or not rgb_runs:
        return
    base = _eval_image(Path(rgb_runs[0]["run"]), view)
    if base is None:
        return
    w = base.shape[1] // 2
    plt = pyplot()
    fig, axes = plt.subplots(
        len(lams) + 1, len(taus), figsize=(2.6 * len(taus), 0.9 * (len(lams) + 1) + 0.6), squeeze=False
    )
    for i, lam in enumerate(lams):
        for j, tau in enumerate(taus):
            ax = axes[i, j]
            run = next((r for r in rs if same(r["tau"], tau) and same(r["lambda"], lam)), None)
            img = _eval_image(Path(run["run"]), view) if run else None
            if img is not None:
                ax.imshow(img[:, w:])
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title("global" if tau >= 1 else f"tau={tau:g}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"lambda={lam:g}", fontsize=8)
    for j, ax in enumerate(axes[-1]):
        ax.set_xticks([])
        ax.set_yticks([])
        if j == 0:
            ax.imshow(base[:, w:])
            ax.set_title("RGB-only (lambda=0)", fontsize=8)
        elif j == 1:
            ax.imshow(base[:, :w])
            ax.set_title("ground truth", fontsize=8)
        else:
            ax.axis("off")
    save_figure(fig, path)


def mask_overlays(results, path: Path, frames: int = 3) -> None:
    """Training images with the unreliable pixels (outside the low-error mask) tinted red, one row per tau."""
    from reliable_depth.io import read_image, read_mask

    masks = []
    for r in results:
        if r.get("mask_kind") == "low" and r.get("mask_name"):
            masks.append((r["tau"], Path(r["scene_path"]) / MASKS_DIR / r["mask_name"]))
    masks = sorted({(t, str(p)) for t, p in masks})
    if not masks:
        return
    plt = pyplot()
    fig, axes = plt.subplots(len(masks), frames, figsize=(4 * frames, 1.4 * len(masks) + 0.5), squeeze=False)
    for i, (tau, folder) in enumerate(masks):
        stems = sorted(p.stem for p in Path(folder).glob("*.png"))[:frames]
        scene = Path(folder).parent.parent
        for j, stem in enumerate(stems):
            img = read_image(scene / "images" / f"{stem}.png").astype(np.float32) / 255
            m = read_mask(Path(folder) / f"{stem}.png")
            tint = img.copy()
            tint[~m] = 0.4 * tint[~m] + 0.6 * np.array([1.0, 0.0, 0.0])
            axes[i, j].imshow(np.clip(tint, 0, 1))
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
            axes[i, j].set_title(f"tau={tau:g} {stem}: {m.mean():.0%} kept", fontsize=8)
    save_figure(fig, path)
