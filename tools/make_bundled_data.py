"""Build the bundled copy of the 30 real KITTI frames (reliable_depth/assets/kitti_sfnd) from the full-size source.

Half resolution (crop to an even size, 2x2 area average, projection matrices scaled to match) and each Velodyne
scan cropped to the points that project into image_2, still in KITTI odometry layout so `prepare-kitti` reads it
like any sequence. Run once by a maintainer: python tools/make_bundled_data.py SOURCE_ROOT
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

from reliable_depth.data.kitti import downscale_image, project_lidar, read_calib, scale_projection
from reliable_depth.io import atomic_path, read_image, write_image

SEQ = "2011_09_26_sfnd"
FACTOR = 2


def main(source: Path, target: Path) -> None:
    src_seq, dst_seq = source / "sequences" / SEQ, target / "sequences" / SEQ
    calib = read_calib(src_seq / "calib.txt")
    lines = []
    for line in (src_seq / "calib.txt").read_text().splitlines():
        key, values = line.split(":", 1)
        if key.startswith("P"):
            P = scale_projection(np.array(values.split(), dtype=float).reshape(3, 4), FACTOR)
            values = " " + " ".join(f"{v:.12e}" for v in P.reshape(-1))
        lines.append(f"{key}:{values}")
    dst_seq.mkdir(parents=True, exist_ok=True)
    (dst_seq / "calib.txt").write_text("\n".join(lines) + "\n")
    shutil.copy(src_seq / "times.txt", dst_seq / "times.txt")
    (target / "poses").mkdir(parents=True, exist_ok=True)
    shutil.copy(source / "poses" / f"{SEQ}.txt", target / "poses" / f"{SEQ}.txt")
    for image_path in sorted((src_seq / "image_2").glob("*.png")):
        image = read_image(image_path)
        write_image(dst_seq / "image_2" / image_path.name, downscale_image(image, FACTOR))
        scan = np.fromfile(src_seq / "velodyne" / f"{image_path.stem}.bin", dtype=np.float32).reshape(-1, 4)
        _, _, _, idx = project_lidar(scan, calib["P2"], calib["Tr"], image.shape[1], image.shape[0])
        with atomic_path(dst_seq / "velodyne" / f"{image_path.stem}.bin") as tmp:
            scan[np.sort(idx)].tofile(tmp)
    src_doc = (source / "SOURCE.md").read_text()
    (target / "SOURCE.md").write_text(
        src_doc + "\n## This copy\nBuilt by tools/make_bundled_data.py: images at half resolution (1242x375 cropped to "
        "1242x374, 2x2 area average, 621x187), P0..P3 scaled to match (u' = (u + 0.5) / 2 - 0.5), every Velodyne "
        "scan cropped to the points in front of camera 2 that project inside its full-size image. Poses, Tr and "
        "times unchanged.\n"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path("reliable_depth/assets/kitti_sfnd"))
