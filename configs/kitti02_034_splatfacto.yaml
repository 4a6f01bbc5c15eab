# The paper's main Splatfacto sweep: KITTI odometry sequence 02, fragment 034 (175 raw frames, every 2nd kept:
# 88 frames, 8 test), tau x lambda grid, 50k iterations, the matched-ratio ablation at (0.18, 0.10) with 3 seeds.
# Point kitti.root at your KITTI odometry folder (sequences/02/{image_2,velodyne,calib.txt,times.txt},
# poses/02.txt). The paper does not print the fragment's first raw frame: set kitti.first to it.
# Depth Anything V2 weights: `huggingface-cli download depth-anything/Depth-Anything-V2-Large-hf --local-dir DIR`
# elsewhere, then set prior.checkpoint to DIR. The paper fits LS in depth space (its eq. 1); DA-V2's relative
# output is disparity, so `space: disparity` is the better-specified fit (see docs/priors.md).
name: kitti02_034_splatfacto
output: runs/kitti02_034_splatfacto
scenes:
  - name: "02/034"
    kitti: {root: /path/to/kitti_odometry, sequence: "02", first: 0, num_frames: 175, subsample: 2, test_every: 10}
methods: [splatfacto-masked]
taus: [0.14, 0.16, 0.18, 0.20, 0.22, 1.0]
lambdas: [0.05, 0.10, 0.15]
seeds: [0]
train: {iters: 50000}
prior: {backend: depth-anything-v2, checkpoint: /path/to/Depth-Anything-V2-Large-hf}
align: {space: depth, fit: lsq, max_depth: 80.0}
ablation: {tau: 0.18, lam: 0.10, kinds: [high, random], mask_seeds: [0, 1, 2]}
executor: local-gpus
