"""Sparse metric anchors from a COLMAP model: each image's own triangulated observations as a z-depth map.

For COLMAP scenes (the paper's Bicycle) the anchors of the alignment are the 3-D points each image observes,
at the pixel where COLMAP observed them and with their camera-frame z. Units are COLMAP's (not metres).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np
from tqdm import tqdm

from reliable_depth.data.scene import COLMAP_ANCHORS_DIR
from reliable_depth.io import DataError, ensure_writable_dir, json_number, read_json, write_json, write_npy


def colmap_anchor_maps(scene: Path, colmap_dir: Optional[Path] = None, output: str = COLMAP_ANCHORS_DIR) -> Dict:
    """Write SCENE/OUTPUT/<stem>.npy for every image of the scene from the COLMAP model; returns a summary."""
    from nerfstudio.data.utils.colmap_parsing_utils import qvec2rotmat, read_model

    scene = Path(scene)
    candidates = [colmap_dir] if colmap_dir else [scene / "colmap" / "sparse" / "0", scene / "sparse" / "0"]
    model_dir = next((Path(c) for c in candidates if c is not None and Path(c).is_dir()), None)
    if model_dir is None:
        raise DataError(f"{scene}: no COLMAP model (looked in {', '.join(str(c) for c in candidates)})")
    try:
        cameras, images, points = read_model(str(model_dir))
    except Exception as err:
        raise DataError(f"{model_dir}: not a readable COLMAP model ({err})") from err
    by_name = {Path(im.name).name: im for im in images.values()}
    meta = read_json(scene / "transforms.json")
    missing = [Path(f["file_path"]).name for f in meta["frames"] if Path(f["file_path"]).name not in by_name]
    if missing:  # checked for every image before any map is written
        raise DataError(f"{model_dir}: image {missing[0]} of the scene is not in the COLMAP model")
    if output == "images" or Path(output).is_absolute():
        raise DataError(f"--output {output!r}: must be a new folder name inside the scene")
    out = ensure_writable_dir(scene / output, "anchor folder")
    counts = {}
    for frame in tqdm(meta["frames"], desc="colmap anchors", unit="img"):
        name = Path(frame["file_path"]).name
        im = by_name[name]
        cam = cameras[im.camera_id]
        seen = im.point3D_ids >= 0
        ids = im.point3D_ids[seen]
        xyz = np.stack([points[i].xyz for i in ids]) if len(ids) else np.zeros((0, 3))
        z = (xyz @ qvec2rotmat(im.qvec).T + im.tvec)[:, 2]
        u = np.floor(im.xys[seen, 0]).astype(int)  # COLMAP pixel centres sit at +0.5
        v = np.floor(im.xys[seen, 1]).astype(int)
        keep = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        depth = np.full(cam.height * cam.width, np.inf)
        np.minimum.at(depth, v[keep] * cam.width + u[keep], z[keep])
        depth[np.isinf(depth)] = 0.0
        write_npy(out / f"{Path(name).stem}.npy", depth.reshape(cam.height, cam.width).astype(np.float32))
        counts[Path(name).stem] = int(keep.sum())
    mean = json_number(np.mean(list(counts.values()))) if counts else None
    summary = {"model": str(model_dir), "anchors_per_image": counts, "mean": mean}
    write_json(out / "anchors.json", summary)
    return summary
