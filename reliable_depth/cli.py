"""`reliable-depth`: the package's own commands (one tyro subcommand per stage)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import tyro
from typing_extensions import Annotated

from reliable_depth.data.kitti import SplitSpec
from reliable_depth.io import DataError


@dataclass
class PrepareKitti:
    """Convert a KITTI odometry sequence into a nerfstudio scene (images, poses, split, LiDAR depth, seed points)."""

    kitti_root: Path
    """KITTI odometry root holding sequences/SEQ/ and poses/SEQ.txt."""
    sequence: str
    """Sequence name, e.g. 02."""
    output: Path
    """Scene folder to write."""
    first: int = 0
    """First raw frame."""
    num_frames: Optional[int] = None
    """Number of raw frames from --first (all if omitted)."""
    subsample: int = 2
    """Keep every n-th raw frame (the paper: 2)."""
    test_every: int = 10
    """Of the kept frames every n-th is a test frame (the paper: 10)."""
    downscale: int = 1
    """Integer image downscale (intrinsics and LiDAR depth follow)."""
    voxel_size: float = 0.1
    """Voxel size in metres for the accumulated LiDAR seed points."""
    max_points: int = 300_000
    """Random subset of at most this many seed points."""
    far_points_per_frame: int = 400
    """Seed points per frame on pixels above the LiDAR's coverage (sky, tall far structure), placed at 80 m."""

    def main(self) -> None:
        from reliable_depth.data.kitti import prepare_kitti

        split = SplitSpec(self.first, self.num_frames, self.subsample, self.test_every)
        meta = prepare_kitti(
            self.kitti_root,
            self.sequence,
            self.output,
            split,
            self.downscale,
            self.voxel_size,
            self.max_points,
            far_points_per_frame=self.far_points_per_frame,
        )
        print(
            f"{self.output}: {len(meta['train_filenames'])} train / {len(meta['test_filenames'])} test frames at "
            f"{meta['w']}x{meta['h']}, {meta['reliable_depth']['num_seed_points']} seed points"
        )


Commands = Union[Annotated[PrepareKitti, tyro.conf.subcommand("prepare-kitti")],]


def entrypoint() -> None:
    command = tyro.cli(Commands)  # type: ignore[arg-type]
    try:
        command.main()
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entrypoint()
