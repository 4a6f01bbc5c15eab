# The paper's Mip-NeRF-360 check on KITTI 05 / fragment 018: RGB-only, global and masked (tau 0.18) at lambda 0.15.
name: kitti05_018_mipnerf360
output: runs/kitti05_018_mipnerf360
scenes:
  - name: "05/018"
    kitti: {root: /path/to/kitti_odometry, sequence: "05", first: 0, num_frames: 175, subsample: 2, test_every: 10}
methods: [mipnerf360-masked]
taus: [0.18, 1.0]
lambdas: [0.15]
seeds: [0]
train: {iters: 50000}
prior: {backend: depth-anything-v2, checkpoint: /path/to/Depth-Anything-V2-Large-hf}
align: {space: depth, fit: lsq}
executor: local-gpus
