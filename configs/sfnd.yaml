# The bundled 30 real KITTI frames (what `make demo` runs, with the CPU settings). Run from the repository root:
#   reliable-depth sweep --config configs/sfnd.yaml && reliable-depth report --runs runs/sfnd/runs --output runs/sfnd/report
name: sfnd
output: runs/sfnd
scenes:
  - name: sfnd
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            downscale: 2, max_points: 6000}
methods: [splatfacto-masked]
taus: [0.18, 1.0]
lambdas: [0.01]
seeds: [0]
train: {iters: 300}
prior: {backend: pydnet}
ablation: {tau: 0.18, lam: 0.01, kinds: [high, random], mask_seeds: [0]}
executor: sequential
