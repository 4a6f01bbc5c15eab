# The recommended recipe of the depth-supervision study (docs/study.md; chosen by the study's stated rule on
# validation views, never the test views): Splatfacto from a random initialisation (no ground-truth depth), the
# inverse-depth L1 loss (Inria 3DGS / gsplat / PVG) at lambda 0.1, the mask at tau auto (chosen per RGB-only model
# on its training views), next to its global run and RGB-only, plus the matched-ratio ablation at the paper's 0.18. On the bundled frames at 621x187, the CPU study's size (docs/study.md: the answer study ran there, 1000 iterations);
# `make demo` runs it (on a GPU with 3000 iterations). From the repository root:
#   reliable-depth sweep --config configs/recommended.yaml
name: recommended
output: runs/recommended
scenes:
  - name: sfnd
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            downscale: 1, max_points: 60000}
methods: [splatfacto-masked]
inits: [random]
taus: [1.0, auto]
lambdas: [0.1]
seeds: [0]
variants:
  - {name: inverse-l1, model: {depth_loss: inverse-l1}}
prior: {backend: pydnet}
align: {space: disparity, fit: robust}   # PyDNet-KITTI's lowest-MAE fit (docs/priors.md)
train: {iters: 1000, random_points: 10000}
ablation: {tau: 0.18, lam: 0.1, kinds: [high, random], mask_seeds: [0]}
executor: sequential
