"""The 30 real KITTI frames shipped with the package (half resolution, LiDAR cropped to camera 2's frustum)."""

from __future__ import annotations

from pathlib import Path

BUNDLED_ROOT = Path(__file__).resolve().parent.parent / "assets" / "kitti_sfnd"
"""KITTI odometry layout: sequences/2011_09_26_sfnd/{image_2, velodyne, calib.txt, times.txt}, poses/."""
BUNDLED_SEQUENCE = "2011_09_26_sfnd"
