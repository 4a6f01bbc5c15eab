# The paper's object-centric check: Mip-NeRF-360 Bicycle, 194 views, every 10th held out, Splatfacto on images
# downscaled by 4 with priors computed at full resolution (the data path reduces them at load time).
# Prepare once:  ns-process-data images --data bicycle/images --output-dir /path/to/bicycle  (COLMAP, PINHOLE),
# add train/val/test_filenames (every 10th test) to its transforms.json, create images_4/ (ns-process-data's
# --num-downscales 2 does), then  reliable-depth colmap-anchors --data /path/to/bicycle  to make colmap_depth/.
# COLMAP anchors are in COLMAP units, so the 80 m clip of KITTI does not apply.
name: bicycle_splatfacto
output: runs/bicycle_splatfacto
scenes:
  - name: bicycle
    data: /path/to/bicycle
methods: [splatfacto-masked]
taus: [0.14, 0.16, 0.18, 0.20, 0.22, 1.0]
lambdas: [0.05, 0.10, 0.15]
seeds: [0]
train: {iters: 50000, data: {downscale_factor: 4}}
prior: {backend: depth-anything-v2, checkpoint: /path/to/Depth-Anything-V2-Large-hf}
align: {space: depth, fit: lsq, max_depth: 1.0e+6, anchors: colmap_depth}
executor: local-gpus
