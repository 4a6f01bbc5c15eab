# The answer study at the size this 2-core CPU allows (docs/study.md): configs/study/answer.yaml's priors, rows and
# rules, 1000 iterations per training (Splatfacto's schedules scaled to it) at the same 621x187 (resolution: half),
# random init with 10,000 points, two trainings at once with one thread each (1.5x the throughput of one training on
# both cores: measured 49 s vs 73 s per RGB-only training on the quiet machine). What differs from the GPU study:
#   iterations 1000 (GPU: 3000 validation / 10,000 reported);
#   val-align runs each prior's own fit only (the far-range options are reported in docs/priors.md, not trained);
#   the order: the recipe's rows first with the screen's recipe (docs/results/study_cpu, 310x93, 1 seed: inverse-l1),
#     then the paper's rows and the high/random ablation (report-paper, report-paper-more, report-paper-10), then
#     val-align and val-forms (the full rule), then report / report-more again for the full rule's recipe per prior;
#     rows are named by their loss form, so both recipes' rows are kept and reported apart.
# Run: OMP_NUM_THREADS=1 python -m experiments.study run --study configs/study/answer_cpu.yaml --selection-from docs/results/study_cpu \
#   --device cpu --jobs-per-gpu 2 --stages val-forms val-align report report-more --work W \
#   --out docs/results/study_answer_cpu --results docs/results/study_answer_cpu --budget-s 36000 --job-s 120
name: study_answer_cpu
iters: 1000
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
    seeds: [0, 1, 2]
    parts:
      - {variants: [all], taus: [1.0, 0.18]}
  val-align:
    views: validation
    seeds: [0, 1, 2]
    options: [none]
    parts:
      - {variants: [recipe], taus: [1.0, 0.18, auto]}
  report:
    # the recipe's rows (RGB-only, global, tau 0.18, tau auto), seeds 0-4
    views: test
    seeds: [0, 1, 2, 3, 4]
    parts:
      - {variants: [recipe], taus: [1.0, 0.18, auto]}
  report-more:
    # the same rows, seeds 5-9: 10 seeds in all
    views: test
    seeds: [5, 6, 7, 8, 9]
    parts:
      - {variants: [recipe], taus: [1.0, 0.18, auto]}
  report-paper:
    # the paper's rows (MSE, lambda 0.1, tau 1 and 0.18) and the matched-ratio high/random ablation at the recipe,
    # seeds 0-2 of both priors first, then report-paper-more (seeds 3, 4); the recipe's tau 0.18 rows are report's
    # (the same trainings)
    views: test
    seeds: [0, 1, 2]
    parts:
      - {variants: [paper], taus: [1.0, 0.18]}
      - {variants: [recipe], taus: [0.18], ablation: {kinds: [high, random], mask_seeds: [0]}}
  report-paper-more:
    views: test
    seeds: [3, 4]
    parts:
      - {variants: [paper], taus: [1.0, 0.18]}
      - {variants: [recipe], taus: [0.18], ablation: {kinds: [high, random], mask_seeds: [0]}}
  report-paper-10:
    # the paper's rows, seeds 5-9 (10 in all), both priors. NOT fixed before the reported runs: added after seeds
    # 0-4 showed the paper's tau 0.18 row closest to the goal (optional stopping); docs/study.md reports the
    # 5-seed intervals beside the 10-seed ones and says so
    views: test
    seeds: [5, 6, 7, 8, 9]
    parts:
      - {variants: [paper], taus: [1.0, 0.18]}
inits: [random]
train: {save_every: 1000, random_points: 10000}
executor: local-gpus
jobs_per_gpu: 2
