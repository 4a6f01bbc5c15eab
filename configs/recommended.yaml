# The recommended recipe of the depth-supervision study (docs/study.md; chosen by the study's stated rules on
# validation views, never the test views): Splatfacto from a random initialisation (no ground-truth depth), the L1
# depth loss at lambda 0.1 with global supervision (tau 1) and the shipped PyDNet-KITTI prior. val-forms (every
# form at its screened lambda, tau 1 and 0.18, 3 seeds, 621x187): L1 global has the best mean validation PSNR among
# the forms at no worse AbsRel than global MSE (15.59 dB against RGB-only 14.72); val-align: of L1 at tau 1, 0.18
# and auto, tau 1 again. The evidence on test views (docs/study.md), which passes the length study's pre-registered
# rule (gain over RGB-only with a 95 % interval above 0 over folds and seeds at the longest length run): 3000
# iterations, 5 folds x 2 seeds: +0.48 dB (+0.16 .. +0.79) on the fold views, +0.40 (+0.13 .. +0.68) on the 15
# between frames; 1000 iterations, one split, 10 seeds: +0.42 (+0.09 .. +0.75). No mask beats this global run at 3000
# iterations (L1 tau 0.18: -0.10 dB, -0.28 .. +0.08). Next to it: RGB-only and the
# matched-ratio ablation at the paper's tau 0.18 (low-, high-error and random masks of the same pixel count), so
# the demo still shows what the mask does. On the bundled frames at 621x187, the CPU study's size (1000
# iterations); `make demo` runs it (on a GPU with 3000 iterations). From the repository root:
#   reliable-depth sweep --config configs/recommended.yaml
name: recommended
output: runs/recommended
scenes:
  - name: sfnd
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            downscale: 1, max_points: 60000}
methods: [splatfacto-masked]
inits: [random]
taus: [1.0]
lambdas: [0.1]
seeds: [0]
variants:
  - {name: l1, model: {depth_loss: l1}}
prior: {backend: pydnet}
align: {space: disparity, fit: robust}   # PyDNet-KITTI's lowest-MAE fit (docs/priors.md)
train: {iters: 1000, random_points: 10000}
ablation: {tau: 0.18, lam: 0.1, kinds: [high, random], mask_seeds: [0]}
executor: sequential
