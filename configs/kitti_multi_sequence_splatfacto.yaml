# The paper's generalisation check: Splatfacto on 02/034, 05/018 and 00/027 with RGB-only, global (tau 1) and
# masked (tau 0.18) at lambda 0.10, three seeds (the paper's best settings retrained over 3 seeds).
# Sequences 00-02 are 1241x376 and 04-12 1226x370: sizes come from the data. Set each fragment's `first`.
name: kitti_multi_sequence_splatfacto
output: runs/kitti_multi_sequence_splatfacto
scenes:
  - name: "02/034"
    kitti: {root: /path/to/kitti_odometry, sequence: "02", first: 0, num_frames: 175, subsample: 2, test_every: 10}
  - name: "05/018"
    kitti: {root: /path/to/kitti_odometry, sequence: "05", first: 0, num_frames: 175, subsample: 2, test_every: 10}
  - name: "00/027"
    kitti: {root: /path/to/kitti_odometry, sequence: "00", first: 0, num_frames: 175, subsample: 2, test_every: 10}
methods: [splatfacto-masked]
taus: [0.18, 1.0]
lambdas: [0.10]
seeds: [0, 1, 2]
train: {iters: 50000}
prior: {backend: depth-anything-v2, checkpoint: /path/to/Depth-Anything-V2-Large-hf}
align: {space: depth, fit: lsq}
executor: local-gpus
