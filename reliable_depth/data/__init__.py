"""Data stage: KITTI preparation and the depth-prior data path shared by both methods."""
