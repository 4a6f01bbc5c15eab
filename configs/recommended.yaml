# The recommended recipe of the depth-supervision study (docs/study.md; chosen by the study's stated rules on
# validation views, never the test views): Splatfacto from a random initialisation (no ground-truth depth), the
# inverse-depth L1 loss (Inria 3DGS / gsplat / PVG) at lambda 0.1 (the CPU screening, 310x93), the shipped
# PyDNet-KITTI prior and the paper's tau 0.18 (val-align: the best mean validation PSNR of tau 1, 0.18 and auto over
# 3 seeds at 621x187, and the better of the two priors), next to its global run and RGB-only, plus the matched-ratio
# ablation at the same tau. On the bundled frames at 621x187, the CPU study's size (1000 iterations); on the test
# views its masked run is not resolved from the global one (docs/study.md: +0.08 dB, 95 % CI -0.10 .. +0.25, 10
# seeds). `make demo` runs it (on a GPU with 3000 iterations). From the repository root:
#   reliable-depth sweep --config configs/recommended.yaml
name: recommended
output: runs/recommended
scenes:
  - name: sfnd
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            downscale: 1, max_points: 60000}
methods: [splatfacto-masked]
inits: [random]
taus: [1.0, 0.18]
lambdas: [0.1]
seeds: [0]
variants:
  - {name: inverse-l1, model: {depth_loss: inverse-l1}}
prior: {backend: pydnet}
align: {space: disparity, fit: robust}   # PyDNet-KITTI's lowest-MAE fit (docs/priors.md)
train: {iters: 1000, random_points: 10000}
ablation: {tau: 0.18, lam: 0.1, kinds: [high, random], mask_seeds: [0]}
executor: sequential
