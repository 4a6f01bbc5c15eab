"""mipnerf360-masked on the CPU: a few hundred rays per step on the bundled frames."""

from __future__ import annotations

import math

import pytest
import torch
from nerfstudio.field_components.spatial_distortions import SceneContraction

from reliable_depth.io import DataError
from reliable_depth.method_configs import mipnerf360_masked_config
from reliable_depth.models.mipnerf360_masked import MipNerf360MaskedModel


def small_trainer(scene, tmp_path, iterations, rays=256, **model_kwargs):
    config = mipnerf360_masked_config(iterations)
    config.machine.device_type = "cpu"
    config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = tmp_path / "outputs"
    config.steps_per_eval_image = config.steps_per_eval_batch = config.steps_per_eval_all_images = 10_000
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.dataparser.depth_dir = "lidar_depth"
    config.pipeline.datamanager.train_num_rays_per_batch = rays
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


def test_patch_pearson_is_rejected_for_ray_batches(scene, tmp_path):
    with pytest.raises(DataError, match="--pipeline.model.depth-loss patch-pearson.*ray batches"):
        small_trainer(scene, tmp_path, 2, depth_loss="patch-pearson")


def test_ray_batch_forms_are_their_formulas(scene, tmp_path):
    trainer = small_trainer(scene, tmp_path, 2, rays=4096, depth_lambda=0.1, depth_pearson_min_pixels=8)
    model = trainer.pipeline.model
    ray_bundle, batch = trainer.pipeline.datamanager.next_train(0)
    batch = {k: v for k, v in batch.items() if k != "depth_clipped"}
    outputs = model(ray_bundle)
    dist, norm = outputs["depth"].detach().double(), outputs["directions_norm"].double()
    z = batch["depth_image"].double()
    m = batch["reliability_mask"] & (z > 0)
    scale = float(model.kwargs["metadata"]["dataparser_scale"])

    def loss(**cfg):
        for key, value in cfg.items():
            setattr(model.config, key, value)
        return model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))["depth_loss"].double()

    target = z * norm  # ray distance
    assert torch.isclose(loss(depth_loss="mse"), 0.1 * ((dist - target)[m] ** 2).mean(), rtol=1e-5)
    l1 = (dist - target)[m].abs() / scale
    assert torch.isclose(loss(depth_loss="l1", depth_units="metres"), 0.1 * l1.mean(), rtol=1e-5)
    kept = l1.sort().values[: l1.numel() - int(0.05 * l1.numel())]  # trimmed over the whole batch
    assert torch.isclose(loss(depth_trim=0.05), 0.1 * kept.mean(), rtol=1e-5)
    # pearson: z-disparities correlated over each image's rays in the batch, averaged over the images.
    cams = batch["indices"][:, 0]
    terms = []
    for c in cams.unique():
        sel = m[:, 0] & (cams == c)
        if sel.sum() >= 8:
            x, y = (norm / dist)[sel, 0], 1 / z[sel, 0]
            terms.append(1 - torch.corrcoef(torch.stack([x, y]))[0, 1])
    assert len(terms) > 1
    assert torch.isclose(loss(depth_loss="pearson", depth_trim=0.0), 0.1 * torch.stack(terms).mean(), rtol=1e-4)
    # Rays whose prior was clipped are left out when asked.
    clipped = torch.zeros_like(m)
    clipped[::2] = True
    model.config.depth_loss, model.config.depth_units, model.config.supervise_clipped = "mse", "scene", False
    out = model.get_loss_dict(outputs, dict(batch, depth_clipped=clipped), model.get_metrics_dict(outputs, batch))
    sel = m & ~clipped
    assert torch.isclose(out["depth_loss"].double(), 0.1 * ((dist - target)[sel] ** 2).mean(), rtol=1e-5)


def test_pearson_with_a_schedule_trains_on_rays(scene, tmp_path, loss_log, lambda_log):
    kwargs = dict(depth_loss="pearson", depth_trim=0.05, depth_lambda_schedule="exponential", depth_lambda_final=0.01)
    trainer = small_trainer(scene, tmp_path, 12, rays=1024, depth_lambda=0.1, depth_pearson_min_pixels=4, **kwargs)
    model = trainer.pipeline.model
    assert model.config.depth_schedule_steps == 12
    seen = loss_log(model)
    lambdas = lambda_log(model)
    trainer.train()
    assert len(seen) == 12 and all(math.isfinite(d["depth_loss"]) and d["depth_loss"] > 0 for d in seen)
    assert lambdas[0] == pytest.approx(0.1) and lambdas[-1] == pytest.approx(0.01)
