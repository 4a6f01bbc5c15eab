"""splatfacto-masked end to end on the CPU, on the bundled real frames (torch rasterizer)."""

from __future__ import annotations

import torch

from reliable_depth.method_configs import splatfacto_masked_config
from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModel


def make_trainer(scene, tmp_path, iterations, **model_kwargs):
    config = splatfacto_masked_config(iterations)
    config.machine.device_type = "cpu"
    config.vis = "tensorboard"
    config.output_dir = tmp_path / "outputs"
    config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.steps_per_save = 10_000
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.dataparser.depth_dir = "lidar_depth"
    for key, value in model_kwargs.items():
        setattr(config.pipeline.model, key, value)
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


@torch.no_grad()
def train_view_psnr(pipeline) -> float:
    model = pipeline.model
    model.eval()
    dm = pipeline.datamanager
    values = []
    for i in range(len(dm.train_dataset)):
        out = model.get_outputs_for_camera(dm.train_dataset.cameras[i : i + 1])
        gt = dm.cached_train[i]["image"].float() / 255.0
        values.append(float(-10 * torch.log10(((out["rgb"] - gt) ** 2).mean())))
    model.train()
    return sum(values) / len(values)


def test_training_raises_train_view_psnr_and_logs_depth_loss(scene, tmp_path, loss_log):
    trainer = make_trainer(scene, tmp_path, 150, num_downscales=1, depth_lambda=0.1)
    model = trainer.pipeline.model
    assert isinstance(model, SplatfactoMaskedModel) and model.device.type == "cpu"
    before = train_view_psnr(trainer.pipeline)
    losses = loss_log(model)
    trainer.train()
    after = train_view_psnr(trainer.pipeline)
    assert after > before + 2.0, (before, after)
    assert all("depth_loss" in d and torch.isfinite(torch.tensor(d["depth_loss"])) for d in losses)
    first, last = sum(d["depth_loss"] for d in losses[:10]), sum(d["depth_loss"] for d in losses[-10:])
    assert last < first  # the rendered depth moves toward the LiDAR target


def test_zero_lambda_adds_no_depth_term(scene, tmp_path):
    trainer = make_trainer(scene, tmp_path, 3, depth_lambda=0.0)
    camera, batch = trainer.pipeline.datamanager.next_train(0)
    model = trainer.pipeline.model
    model.step_cb(trainer.optimizers, 0)
    outputs = model(camera)
    assert outputs["depth"] is None  # trains on an RGB render, like stock Splatfacto
    loss_dict = model.get_loss_dict(outputs, batch)
    assert set(loss_dict) == {"main_loss", "scale_reg"}  # exactly stock Splatfacto's terms
    model.eval()
    with torch.no_grad():
        assert model.get_outputs_for_camera(camera)["depth"].shape[-1] == 1  # evaluation still renders depth


def test_mask_gates_the_depth_loss(scene, tmp_path):
    trainer = make_trainer(scene, tmp_path, 3, depth_lambda=0.1, num_downscales=0)
    model = trainer.pipeline.model
    model.step_cb(trainer.optimizers, 0)
    camera, batch = trainer.pipeline.datamanager.next_train(0)
    outputs = model(camera)
    full = model.get_loss_dict(outputs, batch)["depth_loss"]
    ones = dict(batch, reliability_mask=torch.ones_like(batch["reliability_mask"]))
    assert torch.equal(model.get_loss_dict(outputs, ones)["depth_loss"], full)  # tau = 1 is no mask
    half = torch.zeros_like(batch["reliability_mask"])
    half[:, :155] = True
    gated = model.get_loss_dict(outputs, dict(batch, reliability_mask=half))["depth_loss"]
    target = batch["depth_image"]
    m_eff = half & (target > 0)
    assert outputs["depth"] is None  # training reads accumulated depth; expected depth is formed inside the loss
    expected_depth = outputs["accumulated_depth"] / outputs["accumulation"].clamp(min=1e-10)
    expected = 0.1 * ((expected_depth - target)[m_eff] ** 2).mean()
    assert torch.isclose(gated, expected) and not torch.isclose(gated, full)
    none = dict(batch, reliability_mask=torch.zeros_like(half))
    assert model.get_loss_dict(outputs, none)["depth_loss"].item() == 0.0


def test_eval_images_are_nerfstudios_pixels_and_names(scene, tmp_path):
    from nerfstudio.pipelines.base_pipeline import VanillaPipeline

    from reliable_depth.io import read_image

    pipeline = make_trainer(scene, tmp_path, 3, depth_lambda=0.1).pipeline
    ours, stock = tmp_path / "ours", tmp_path / "stock"
    m_ours = pipeline.get_average_eval_image_metrics(output_path=ours, get_std=True)
    m_stock = VanillaPipeline.get_average_eval_image_metrics(pipeline, output_path=stock, get_std=True)
    names = sorted(p.name for p in stock.glob("*.png"))
    assert names and names == sorted(p.name for p in ours.glob("*.png"))
    assert any("depth_prior_vs_render" in n for n in names) and any("reliability_mask" in n for n in names)
    for name in names:  # same pixels as torchvision's save_image
        assert (read_image(ours / name) == read_image(stock / name)).all(), name
    assert m_ours["psnr"] == m_stock["psnr"] and m_ours["lpips"] is None


def test_training_depth_is_the_expected_depth_evaluation_renders(scene, tmp_path):
    trainer = make_trainer(scene, tmp_path, 3, depth_lambda=0.1, num_downscales=0, output_depth_during_training=True)
    model = trainer.pipeline.model
    model.step_cb(trainer.optimizers, 0)
    camera, _ = trainer.pipeline.datamanager.next_train(0)
    train_depth = model(camera)["depth"].detach()
    model.eval()
    with torch.no_grad():
        eval_depth = model.get_outputs_for_camera(camera)["depth"]
    assert torch.allclose(train_depth, eval_depth, rtol=1e-5, atol=1e-5)  # RGB+D / alpha == gsplat's RGB+ED
