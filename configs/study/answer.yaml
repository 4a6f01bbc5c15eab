# The study that answers issue 23 (docs/study.md): both priors, 5 seeds per reported row (10 for the recipe's rows),
# paired 95 % t-intervals, the bundled 621x187 frames (resolution: half). Run by `experiments/study.py run --study
# configs/study/answer.yaml` (stage by stage, each (stage, prior, alignment option) one sweep; resumable per job).
#
# Selection never sees the test views: the val-* stages train on 10 of the 12 training views and score on the 2 held
# out (experiments/study.py HELD_OUT_POSITIONS); the report stages train on all 12 and score on the 3 test views. Rules,
# fixed before the reported runs (experiments/study.py answer_selection):
#   lambda per form: the screen's (configs/study_depth.yaml stage screen, or --selection-from, e.g. the CPU
#     screening docs/results/study_cpu: validation views, seed 0);
#   recipe form per prior (val-forms, seeds 0-2): the (form, tau in {1, 0.18}) with the best mean validation PSNR
#     among those whose mean AbsRel is no worse than that prior's global MSE run's;
#   alignment option per prior (val-align, seeds 0-2, the recipe at tau 1, 0.18 and auto): an option joins the
#     prior's alignment when its mean PSNR over seeds and taus beats the prior's own alignment at no worse mean AbsRel;
#   recipe tau (for configs/recommended.yaml): 1, 0.18 or auto, the best mean validation PSNR in val-align;
#   recipe prior: the prior whose recipe has the higher mean validation PSNR.
# Where a validation stage has not run, the choice falls back to the screen's (said in the output and the records).
name: study_answer
iters: 10000
resolution: half
priors:
  # each network with the fit of docs/priors.md with its lowest MAE against LiDAR (kitti_odom_sfnd, 30 frames)
  pydnet-kitti:
    # shipped MIT weights; disparity space, robust: MAE 4.48 m, AbsRel 0.359 (depth/robust: 4.49 m, 0.327)
    prior: {backend: pydnet}
    align: {space: disparity, fit: robust}
  pydnet-wild:
    # PyDNet++ "wild", research-only weights, never shipped (outputs packed by benchmarks/scenes.py for the
    # GPU machine, read there as SCENE/priors/pydnet_wild); depth space, robust: MAE 4.39 m, AbsRel 0.306
    prior: {backend: pydnet, checkpoint: ../shared/models/pydnet_wild/optimized_pydnet++.tflite, name: pydnet_wild}
    align: {space: depth, fit: robust}
align_options:
  # the far-range options of the alignment (reliable_depth/alignment.py), tried per prior in val-align
  bound-shift: {bound_shift: true}   # disparity fits of a disparity prior only (pydnet-kitti)
  beyond-reach: {beyond_reach: 0.5}
paper: {name: paper-mse, model: {depth_loss: mse}, lambdas: [0.1]}   # the paper's loss and weight
stages:
  val-forms:
    views: validation
    iters: 3000
    seeds: [0, 1, 2]
    parts:
      - {variants: [all], taus: [1.0, 0.18]}
  val-align:
    views: validation
    iters: 3000
    seeds: [0, 1, 2]
    options: [none, bound-shift, beyond-reach]
    parts:
      - {variants: [recipe], taus: [1.0, 0.18, auto]}
  report:
    views: test
    seeds: [0, 1, 2, 3, 4]
    parts:
      - {variants: [paper], taus: [1.0, 0.18]}
      - {variants: [recipe], taus: [1.0, 0.18, auto], ablation: {kinds: [high, random], mask_seeds: [0]}}
  report-more:
    # the recipe's rows (RGB-only, global, tau 0.18, tau auto) with seeds 5-9: 10 seeds in all
    views: test
    seeds: [5, 6, 7, 8, 9]
    parts:
      - {variants: [recipe], taus: [1.0, 0.18, auto]}
inits: [random]   # Splatfacto random_init: no ground-truth geometry at the start (the paper's setting)
train: {save_every: 5000, random_points: 10000}
executor: local-gpus
jobs_per_gpu: 8
