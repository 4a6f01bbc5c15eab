# The paper's Mip-NeRF-360 sweep on KITTI 02 / fragment 034 (see kitti02_034_splatfacto.yaml for the data notes).
name: kitti02_034_mipnerf360
output: runs/kitti02_034_mipnerf360
scenes:
  - name: "02/034"
    kitti: {root: /path/to/kitti_odometry, sequence: "02", first: 0, num_frames: 175, subsample: 2, test_every: 10}
methods: [mipnerf360-masked]
taus: [0.14, 0.16, 0.18, 0.20, 0.22, 1.0]
lambdas: [0.05, 0.10, 0.15]
seeds: [0]
train: {iters: 50000}
prior: {backend: depth-anything-v2, checkpoint: /path/to/Depth-Anything-V2-Large-hf}
align: {space: depth, fit: lsq}
executor: local-gpus
