"""mipnerf360-masked on the CPU: a few hundred rays per step on the bundled frames."""

from __future__ import annotations

import torch
from nerfstudio.field_components.spatial_distortions import SceneContraction

from reliable_depth.method_configs import mipnerf360_masked_config
from reliable_depth.models.mipnerf360_masked import MipNerf360MaskedModel


def small_trainer(scene, tmp_path, iterations, **model_kwargs):
    config = mipnerf360_masked_config(iterations)
    config.machine.device_type = "cpu"
    config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = tmp_path / "outputs"
    config.steps_per_eval_image = config.steps_per_eval_batch = config.steps_per_eval_all_images = 10_000
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.dataparser.depth_dir = "lidar_depth"
    config.pipeline.datamanager.train_num_rays_per_batch = 256
    model = config.pipeline.model
    model.nerf_mlp_width, model.proposal_mlp_width = 64, 32
    model.num_proposal_samples_per_ray, model.num_nerf_samples_per_ray = (32, 32), 16
    for key, value in model_kwargs.items():
        setattr(model, key, value)
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def test_it_is_a_mip_nerf_360(scene, tmp_path):
    model = small_trainer(scene, tmp_path, 2).pipeline.model
    assert isinstance(model, MipNerf360MaskedModel)
    assert model.field.use_integrated_encoding and isinstance(model.field.spatial_distortion, SceneContraction)
    assert model.field.spatial_distortion.order is None  # the L2 ball: valid for Gaussians
    assert len(model.proposal_networks) == 2 and not model.proposal_networks[0].use_integrated_encoding
    # The paper's octaves: the first L features of x = (a, 0, 0) are sin(2 pi 2^k a) for k = 0 .. L-1.
    L = model.config.ipe_num_frequencies
    a = 0.013
    out = model.field.position_encoding(torch.tensor([[a, 0.0, 0.0]]))[0]
    assert out.shape[-1] == 3 * (2 * L + 1)
    octaves = 2.0 ** torch.arange(L, dtype=torch.float64)
    assert torch.allclose(out[:L].double(), torch.sin(2 * torch.pi * octaves * a), atol=1e-3)


def test_training_loss_falls_with_distortion_and_depth_terms(scene, tmp_path, loss_log):
    trainer = small_trainer(scene, tmp_path, 150, depth_lambda=0.1)
    seen = loss_log(trainer.pipeline.model)
    trainer.train()
    assert set(seen[0]) == {"rgb_loss", "interlevel_loss", "distortion_loss", "depth_loss"}
    assert all(torch.isfinite(torch.tensor(list(d.values()))).all() for d in seen)
    assert all(d["distortion_loss"] > 0 for d in seen[10:])

    def mean(key, part):
        return sum(d[key] for d in part) / len(part)

    assert mean("rgb_loss", seen[-20:]) < 0.7 * mean("rgb_loss", seen[:20])
    assert mean("depth_loss", seen[-20:]) < mean("depth_loss", seen[:20])
