"""splatfacto-masked end to end on the CPU, on the bundled real frames (torch rasterizer)."""

from __future__ import annotations

import math

import pytest
import torch

from reliable_depth.losses import depth_lambda_at
from reliable_depth.method_configs import splatfacto_masked_config
from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModel


def make_trainer(scene, tmp_path, iterations, trainer_kwargs=None, **model_kwargs):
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
    for key, value in (trainer_kwargs or {}).items():
        setattr(config, key, value)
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


def one_step(scene, tmp_path, **model_kwargs):
    """A trainer at full resolution and one training render of the first image (no optimizer step)."""
    trainer = make_trainer(scene, tmp_path, 3, depth_lambda=0.1, num_downscales=0, **model_kwargs)
    model = trainer.pipeline.model
    model.step_cb(trainer.optimizers, 0)
    camera, batch = trainer.pipeline.datamanager.next_train(0)
    batch = {k: v for k, v in batch.items() if k != "depth_clipped"}
    return model, batch, model(camera)


def direct_patch_pearson(x, y, m, patch, min_pixels):
    terms = []
    for i in range(0, x.shape[0], patch):
        for j in range(0, x.shape[1], patch):
            mm = m[i : i + patch, j : j + patch]
            if mm.sum() >= min_pixels:
                xs, ys = x[i : i + patch, j : j + patch][mm], y[i : i + patch, j : j + patch][mm]
                terms.append(1 - torch.corrcoef(torch.stack([xs, ys]))[0, 1])
    return torch.stack(terms).mean()


def test_each_depth_loss_form_is_its_formula_on_the_render(scene, tmp_path):
    model, batch, outputs = one_step(scene, tmp_path)
    ed = (outputs["accumulated_depth"] / outputs["accumulation"].clamp(min=1e-10)).detach().double()
    target = batch["depth_image"].double()
    m = batch["reliability_mask"] & (target > 0)
    scale = float(model.kwargs["metadata"]["dataparser_scale"])
    direct = {
        "mse": lambda p, t: ((p - t) ** 2)[m].mean(),
        "l1": lambda p, t: (p - t)[m].abs().mean(),
        "inverse-l1": lambda p, t: (1 / p - 1 / t)[m].abs().mean(),
        "log-l1": lambda p, t: (torch.log(p) - torch.log(t))[m].abs().mean(),
        "pearson": lambda p, t: 1 - torch.corrcoef(torch.stack([1 / p[m], 1 / t[m]]))[0, 1],
        "patch-pearson": lambda p, t: direct_patch_pearson(1 / p[..., 0], 1 / t[..., 0], m[..., 0], 32, 16),
    }
    assert (ed[m] > 0).all()
    for form, formula in direct.items():
        for units, u in (("scene", 1.0), ("metres", 1 / scale)):
            model.config.depth_loss, model.config.depth_units = form, units
            loss = model.get_loss_dict(outputs, batch)["depth_loss"]
            expected = 0.1 * formula(ed * u, target * u)
            assert torch.isclose(loss.double(), expected, rtol=1e-4), (form, units, float(loss), float(expected))
    # Units matter for the metric forms only: metres = scene / scale (l1) and / scale^2 (mse).
    model.config.depth_loss = "l1"
    losses = {}
    for units in ("scene", "metres"):
        model.config.depth_units = units
        losses[units] = float(model.get_loss_dict(outputs, batch)["depth_loss"])
    assert losses["metres"] == pytest.approx(losses["scene"] / scale, rel=1e-5)


def test_clipped_pixels_are_left_out_only_when_asked(scene, tmp_path):
    model, batch, outputs = one_step(scene, tmp_path)
    ed = outputs["accumulated_depth"] / outputs["accumulation"].clamp(min=1e-10)
    target = batch["depth_image"]
    m = batch["reliability_mask"] & (target > 0)
    clipped = torch.zeros_like(m)
    clipped[:30] = True  # the top rows: where a prior clips the sky
    with_clip = dict(batch, depth_clipped=clipped)
    full = model.get_loss_dict(outputs, with_clip)["depth_loss"]
    assert torch.isclose(full, 0.1 * ((ed - target)[m] ** 2).mean())  # the paper: clipped pixels supervised
    model.config.supervise_clipped = False
    kept = m & ~clipped
    assert torch.isclose(model.get_loss_dict(outputs, with_clip)["depth_loss"], 0.1 * ((ed - target)[kept] ** 2).mean())
    # Without clip masks: the pixels at the image's largest target are taken as clipped, with one warning.
    top = target[m].max()
    fallback = m & ~(target >= top * (1 - 1e-6))
    assert fallback.sum() < m.sum()
    with pytest.warns(UserWarning, match="no depth_clipped masks"):
        loss = model.get_loss_dict(outputs, batch)["depth_loss"]
    assert torch.isclose(loss, 0.1 * ((ed - target)[fallback] ** 2).mean())


def test_trimmed_mse_and_the_exponential_schedule(scene, tmp_path):
    model, batch, outputs = one_step(
        scene, tmp_path, depth_trim=0.05, depth_lambda_schedule="exponential", depth_lambda_final=0.001
    )
    steps = model.config.depth_schedule_steps
    assert steps == 3  # method_configs sets the schedule's span from its iterations
    ed = (outputs["accumulated_depth"] / outputs["accumulation"].clamp(min=1e-10)).detach()
    target = batch["depth_image"]
    m = batch["reliability_mask"] & (target > 0)
    errors = ((ed - target)[m] ** 2).sort().values
    kept = errors[: errors.numel() - int(0.05 * errors.numel())]
    for step, lam in ((0, 0.1), (1, 0.01), (2, 0.001)):  # log-linear over steps 0 .. steps - 1
        model.step = step
        assert model.get_metrics_dict(outputs, batch)["depth_lambda"] == pytest.approx(lam)
        loss = model.get_loss_dict(outputs, batch)["depth_loss"]
        assert torch.isclose(loss, lam * kept.mean(), rtol=1e-5), (step, float(loss))
    model.config.depth_trim = 0.0
    loss = model.get_loss_dict(outputs, batch)["depth_loss"]  # the cached fused path, scaled by the schedule
    assert torch.isclose(loss, 0.001 * ((ed - target)[m] ** 2).mean(), rtol=1e-5)


def test_a_resumed_training_trains_the_loaded_gaussians(scene, tmp_path, loss_log, lambda_log):
    """Issue 12: the optimizers must hold the loaded Parameters, so the resumed run changes the model. Also trains
    a correlation form with its weight schedule across the resume (absolute steps of a 16-step run)."""
    kwargs = dict(depth_loss="patch-pearson", depth_lambda_schedule="exponential", depth_lambda_final=0.01)
    first = make_trainer(scene, tmp_path / "a", 16, {"max_num_iterations": 10}, depth_lambda=0.1, **kwargs)
    seen = loss_log(first.pipeline.model)
    first.train()  # steps 0 .. 9 of the 16
    assert all(math.isfinite(d["depth_loss"]) and d["depth_loss"] > 0 for d in seen)
    ckpt_dir = first.checkpoint_dir
    saved = torch.load(sorted(ckpt_dir.glob("*.ckpt"))[-1], map_location="cpu", weights_only=False)
    assert saved["step"] == 9

    resume = {"max_num_iterations": 6, "load_dir": ckpt_dir}  # nerfstudio counts the remaining steps
    second = make_trainer(scene, tmp_path / "b", 16, resume, depth_lambda=0.1, **kwargs)
    model = second.pipeline.model
    assert model.config.depth_schedule_steps == 16
    loaded = {k: v.detach().clone() for k, v in model.gauss_params.items()}
    for name, value in loaded.items():
        assert torch.equal(value, saved["pipeline"][f"_model.gauss_params.{name}"])
        group = second.optimizers.optimizers[name].param_groups[0]["params"][0]
        assert group is model.gauss_params[name]
        state = second.optimizers.optimizers[name].state[group]  # Adam's moments restored onto the same tensor
        assert torch.equal(state["exp_avg"], saved["optimizers"][name]["state"][0]["exp_avg"])
    lambdas = lambda_log(model)
    second.train()  # steps 10 .. 15
    for name, value in loaded.items():
        param = model.gauss_params[name]
        assert second.optimizers.optimizers[name].param_groups[0]["params"][0] is param
        assert not torch.equal(param.detach(), value), name  # the loaded Gaussians are trained
    assert lambdas[0] == pytest.approx(depth_lambda_at(10, 0.1, "exponential", 0.01, 16))
    assert lambdas[-1] == pytest.approx(0.01)  # the run's last step reaches the final weight


def test_a_pointwise_form_in_metres_with_trimming_trains(scene, tmp_path, loss_log):
    trainer = make_trainer(
        scene, tmp_path, 20, depth_lambda=0.1, depth_loss="inverse-l1", depth_units="metres", depth_trim=0.05
    )
    seen = loss_log(trainer.pipeline.model)
    trainer.train()
    assert len(seen) == 20 and all(math.isfinite(d["depth_loss"]) for d in seen)
    assert sum(d["depth_loss"] for d in seen[-5:]) < sum(d["depth_loss"] for d in seen[:5])
