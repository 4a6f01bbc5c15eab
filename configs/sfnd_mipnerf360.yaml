# Mip-NeRF-360 on the bundled frames with CPU-sized settings (small MLPs, 1024 rays, 500 iterations):
#   reliable-depth sweep --config configs/sfnd_mipnerf360.yaml
name: sfnd_mipnerf360
output: runs/sfnd_mipnerf360
scenes:
  - name: sfnd
    kitti: {root: reliable_depth/assets/kitti_sfnd, sequence: 2011_09_26_sfnd, subsample: 2, test_every: 5,
            downscale: 2, max_points: 6000}
methods: [mipnerf360-masked]
taus: [0.18, 1.0]
lambdas: [0.01]
seeds: [0]
train:
  iters: 500
  device: cpu
  mipnerf360: {train_num_rays_per_batch: 1024, nerf_mlp_width: 64, proposal_mlp_width: 32,
               num_proposal_samples_per_ray: [48, 32], num_nerf_samples_per_ray: 24, eval_num_rays_per_chunk: 4096}
prior: {backend: pydnet}
executor: sequential
