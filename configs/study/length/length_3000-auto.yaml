# The length study (docs/study_length_plan.md, pre-registered):
#   the L1 tau auto arm (it shares the main config's output, so its RGB-only baselines are the same runs).
# 3000 iterations per training (Splatfacto's schedules scaled to it), the bundled fragment at 621x187 in 5 folds
# (--test-offset k: fold k's test views are sparse positions k, k+5, k+10) with the 15 skipped frames as a second test
# set (--between). Arms fixed in the plan; every one is reported. Run from the repository root:
#   reliable-depth sweep --config configs/study/length/length_3000-auto.yaml
name: length-3000-auto
output: runs/length_3000
scenes:
  - name: fold0
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            test_offset: 0, between: true, downscale: 1, max_points: 60000}
  - name: fold1
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            test_offset: 1, between: true, downscale: 1, max_points: 60000}
  - name: fold2
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            test_offset: 2, between: true, downscale: 1, max_points: 60000}
  - name: fold3
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            test_offset: 3, between: true, downscale: 1, max_points: 60000}
  - name: fold4
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            test_offset: 4, between: true, downscale: 1, max_points: 60000}
methods: [splatfacto-masked]
inits: [random]
taus: [auto]
lambdas: [0.1]
seeds: [0, 1]
variants:
  - {name: l1, model: {depth_loss: l1}}
prior: {backend: pydnet}
align: {space: disparity, fit: robust}   # PyDNet-KITTI's lowest-MAE fit (docs/priors.md)
train: {iters: 3000, random_points: 10000}
executor: local-gpus   # on a CPU-only machine: jobs_per_gpu trainings at once
jobs_per_gpu: 2
