# The length study of issue 31, exactly as docs/study_length_plan.md pre-registers it (arms, folds, lengths, seeds
# fixed there; every arm reported, nothing selected). The bundled fragment at 621x187 prepared with --between (15
# sparse frames, the 15 skipped ones listed as between_filenames), 5 folds (fold k: sparse positions k, k+5, k+10
# are its test views; every fold's scene lists the same 30 frames, so nerfstudio normalises their poses alike), 2
# seeds; PyDNet-KITTI aligned in disparity space with the robust fit; random init of 10,000 Gaussians; lambda 0.1;
# each supervised run's mask cut from the RGB-only model of the same length, fold and seed (one arm folder per
# length and fold). Every model is also evaluated on the 15 between frames (records' `between`) and carries the
# plan's diagnostics (`diagnostics`: Gaussian count; RGB-only training-view metrics; mask coverage and the prior's
# error inside vs outside it), experiments/study/extras.py.
#
# Run on this 2-core CPU, stage by stage in the plan's order (3000, then 10,000, then 1000; tau auto at 10,000 when
# time allows); resumable: the same command goes on where it stopped (finished jobs are kept in --out):
#   OMP_NUM_THREADS=1 python -m experiments.study run --study configs/study/length.yaml --device cpu --jobs-per-gpu 2 \
#     --stages len-3000 --work /tmp/study_length --out docs/results/study_length --results docs/results/study_length \
#     --budget-s 36000 --job-s 3600
#   (then --stages len-10000 --job-s 14400, len-10000-auto --job-s 14400, len-1000 --job-s 900; Mip-NeRF-360:
#   mip-1000 --job-s 660). --job-s is a job's
#   expected wall time (none starts later than budget - job-s): under the present load a 1000-iteration training
#   took 503-744 s two at once, and a 10,000-iteration one passes 90,000 Gaussians by step 2000 at 1.6-1.8 s a step
#   (docs/benchmarks.md, "CPU: 10,000-iteration trainings"): hours each on this CPU.
#   python -m experiments.study plan --study configs/study/length.yaml --jobs-per-gpu 2          # trainings per stage
#   python -m experiments.study show --study configs/study/length.yaml --results docs/results/study_length
#   python -m experiments.study figure --study configs/study/length.yaml --results docs/results/study_length \
#     --out docs/study_length_ci.png
# A smoke run of the whole chain (310x93, fold 0, 30 and 10 iterations):
#   python -m experiments.study run --study configs/study/length.yaml --smoke --iters-scale 0.01 --folds 0 \
#     --device cpu --jobs-per-gpu 2 --stages len-3000 len-1000 --work /tmp/len_smoke --out /tmp/len_smoke/out \
#     --results /tmp/len_smoke/out
name: study_length
iters: [3000, 10000, 1000]
folds: [0, 1, 2, 3, 4]
resolution: half
between: true       # prepare the scene with --between; evaluate every model on the between frames too
diagnostics: true   # the plan's "Diagnostics per length" in every record
priors:
  pydnet-kitti:
    prior: {backend: pydnet}                 # the shipped MIT weights
    align: {space: disparity, fit: robust}
paper: {name: paper-mse, model: {depth_loss: mse}, lambdas: [0.1]}   # the paper's loss and weight
stages:
  len-3000:
    views: test
    iters: 3000
    seeds: [0, 1]
    parts:
      - variants: &pairs
          - paper
          - {name: l1, model: {depth_loss: l1}, lambdas: [0.1]}
          - {name: inverse-l1, model: {depth_loss: inverse-l1}, lambdas: [0.1]}
        taus: [1.0, 0.18]
      - &auto {variants: [{name: l1, model: {depth_loss: l1}, lambdas: [0.1]}], taus: [auto]}
  len-10000:
    # RGB-only and the MSE, L1 and inverse-l1 pairs; tau auto is len-10000-auto (the same arm folders and baselines)
    views: test
    iters: 10000
    seeds: [0, 1]
    parts:
      - {variants: *pairs, taus: [1.0, 0.18]}
  len-10000-auto:
    views: test
    iters: 10000
    seeds: [0, 1]
    parts:
      - *auto
  len-1000:
    # the cheapest, last: ties this study to the earlier 1000-iteration answer (docs/study.md) on the same folds
    views: test
    iters: 1000
    seeds: [0, 1]
    parts:
      - {variants: *pairs, taus: [1.0, 0.18]}
      - *auto
  mip-1000:
    # docs/study_length_plan.md, "Mip-NeRF-360": RGB-only and the paper's arm (MSE, lambda 0.1, tau 1 and 0.18) on
    # Mip-NeRF-360 with configs/sfnd_mipnerf360.yaml's small CPU settings, the 5 folds, seed 0, at the longest length
    # those settings allow in 10 minutes per training on this CPU. Measured before its runs (2026-12-18 16:11 UTC, one
    # thread, beside the study's two trainings): 0.57 s per iteration (40 iterations in 22.9 s at 621x187), so 10
    # minutes is about 1050 iterations of training; 1000 is the round length below it. The evaluations come on top:
    # the smoke (310x93) rendered about 3000 rays/s, so each 621x187 view takes about 40 s (an RGB-only model renders
    # its 3 test, 12 training (masks, diagnostics: twice) and 15 between views; a supervised one its test and
    # between views). Its own arm folders (test-1000-foldK-mipnerf360-...) and RGB-only models, apart from
    # len-1000's Splatfacto ones.
    views: test
    iters: 1000
    seeds: [0]
    method: mipnerf360-masked
    train:
      mipnerf360:
        train_num_rays_per_batch: 1024
        nerf_mlp_width: 64
        proposal_mlp_width: 32
        num_proposal_samples_per_ray: [48, 32]
        num_nerf_samples_per_ray: 24
        eval_num_rays_per_chunk: 4096
    parts:
      - {variants: [paper], taus: [1.0, 0.18]}
inits: [random]   # Splatfacto random_init, no ground-truth geometry (the paper's setting)
train: {save_every: 1000, random_points: 10000}
executor: local-gpus   # on a CPU-only machine: jobs_per_gpu trainings at once, one thread each
jobs_per_gpu: 2
