"""Splatfacto with a reliability-masked depth prior loss (the paper's Splatfacto backbone).

L = L_rgb + depth_lambda * mean over M_eff of (d_hat - d)^2, M_eff = reliability mask AND valid depth target,
where d_hat is gsplat's expected z-depth (accumulated depth, a fourth channel, over alpha) and d the aligned prior.
With depth_lambda = 0 training renders RGB only, like stock Splatfacto. `depth_loss` swaps eq. 6 for the peers'
forms (reliable_depth.losses); the mask selects the pixels of every form.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Dict, List, Type, Union

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig, get_viewmat

from reliable_depth.data.dataset import check_depth_targets
from reliable_depth.depth_options import (
    POINTWISE_FORMS,
    DepthModelOptions,
    check_depth_loss_options,
    warn_schedule_length,
)
from reliable_depth.losses import (
    ALPHA_EPS,
    clipped_fallback,
    depth_lambda_at,
    depth_loss_weights,
    downscale_depth_and_mask,
    expected_depth_squared_error,
    inverse_depth,
    patch_groups,
    pearson_depth_loss,
    pointwise_depth_loss,
    trim_mask,
    valid_depth,
)
from reliable_depth.models.evaluation import depth_eval_images, depth_metrics, offline_lpips
from reliable_depth.models.ssim import CpuSSIM
from reliable_depth.rasterizer import rasterization


@dataclass
class SplatfactoMaskedModelConfig(SplatfactoModelConfig, DepthModelOptions):
    """Splatfacto + masked depth supervision (`DepthModelOptions`); everything else is stock Splatfacto."""

    _target: Type = field(default_factory=lambda: SplatfactoMaskedModel)
    output_depth_during_training: bool = False
    """Render depth during training also when depth_lambda = 0 (with depth_lambda > 0 it is always rendered)."""


class SplatfactoMaskedModel(SplatfactoModel):
    """Splatfacto whose loss adds the masked depth term, rendering on gsplat's CUDA kernels or the torch fallback."""

    config: SplatfactoMaskedModelConfig

    def populate_modules(self):
        check_depth_loss_options(self.config, ray_batches=False)
        check_depth_targets(self.kwargs["metadata"], self.config.depth_lambda)
        seed = self.seed_points
        has_colors = seed is not None and not self.config.random_init and seed[1].shape[0] > 0
        if has_colors:
            # Splatfacto builds seed colours with .cuda(); let it initialise without them and set them here.
            self.seed_points = (seed[0], seed[1][:0])
        with offline_lpips():
            super().populate_modules()
        self.ssim = CpuSSIM(self.ssim)  # pytorch_msssim's value; on a CPU through the compiled kernel
        self.seed_points = seed
        if has_colors:
            rgb = seed[1].float() / 255
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"].data.copy_(dc)

    def load_state_dict(self, state_dict, strict: bool = True, **kwargs):  # type: ignore[override]
        """Load a checkpoint into the existing Gaussian Parameters (resized through `.data`), keeping their identity.

        Splatfacto's load_state_dict (nerfstudio 1.1.5 models/splatfacto.py) replaces every `gauss_params` entry by a
        new Parameter. The Trainer builds the optimizers before it loads a checkpoint (engine/trainer.py: setup ->
        setup_optimizers, then _load_checkpoint), so a resumed training would step orphaned tensors: the model would
        not change, and gsplat's next refinement would rebuild the Gaussians from the orphans. Resizing in place keeps
        the optimizers' parameters the model's, and `optimizers.load_optimizers` then restores Adam's moments onto them.
        """
        self.step = 30000  # as Splatfacto: a loaded model renders with its full SH degree until step_cb sets the step
        state = dict(state_dict)
        if "means" in state:  # Splatfacto's remap of old checkpoints (means -> gauss_params.means)
            for p in ("means", "scales", "quats", "features_dc", "features_rest", "opacities"):
                state[f"gauss_params.{p}"] = state.pop(p)
        n = state["gauss_params.means"].shape[0]
        for param in self.gauss_params.values():
            param.data = param.data.new_zeros((n,) + tuple(param.shape[1:]))
        return torch.nn.Module.load_state_dict(self, state, strict=strict, **kwargs)

    def get_gt_img(self, image: torch.Tensor):
        """Splatfacto's get_gt_img, kept per training image and resolution level (it converts uint8 to float and
        resizes twice per step: metrics and loss). The entry holds its source, so the address stays its own.

        CPU images only: there the datamanager hands out its cached tensor itself every step; a device copy made per
        step (images cached on the CPU, model on a GPU) would be a new tensor each time and the cache would grow
        without bound, while on a GPU the conversion costs next to nothing."""
        if not self.training or image.device.type != "cpu":
            return super().get_gt_img(image)
        key = (image.data_ptr(), tuple(image.shape), image.dtype, self._get_downscale_factor())
        cache = self.__dict__.setdefault("_gt_cache", {})
        if key not in cache:  # the held source keeps its address from being reused by another tensor
            cache[key] = (image, super().get_gt_img(image))
        return cache[key][1]

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, list]]:
        """Splatfacto's get_outputs on any device: the same steps, with `reliable_depth.rasterization`."""
        # Mirrors nerfstudio 1.1.5 nerfstudio/models/splatfacto.py SplatfactoModel.get_outputs (same steps, order and
        # rasterization arguments). Differences: `rasterization` is reliable_depth.rasterizer's (gsplat's CUDA kernels,
        # or a torch fallback on a CPU); K goes to the model's device (upstream: .cuda()); a non-Cameras argument
        # raises (upstream: prints, returns {}); no rasterize_mode check (the config's Literal holds it); training with
        # a depth term renders RGB+D and returns the accumulated depth as "accumulated_depth" (the loss divides by
        # alpha itself; upstream trains on RGB, or RGB+ED with output_depth_during_training); RGB and depth are split
        # in one op; cropping indexes a dict of the parameters instead of six named tensors.
        if not isinstance(camera, Cameras):
            raise TypeError("get_outputs expects a Cameras object")
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            camera_to_world = self.camera_optimizer.apply_to_camera(camera)
        else:
            camera_to_world = camera.camera_to_worlds

        params = {k: self.gauss_params[k] for k in ("means", "quats", "scales", "opacities", "features_dc")}
        params["features_rest"] = self.features_rest
        if self.crop_box is not None and not self.training:
            crop_ids = self.crop_box.within(self.means).squeeze()
            if crop_ids.sum() == 0:
                return self.get_empty_outputs(
                    int(camera.width.item()), int(camera.height.item()), self.background_color
                )
            params = {k: v[crop_ids] for k, v in params.items()}
        colors = torch.cat((params["features_dc"][:, None, :], params["features_rest"]), dim=1)

        scale = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale)
        viewmat = get_viewmat(camera_to_world)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale)

        render_mode = self._render_mode()
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors, sh_degree = torch.sigmoid(colors).squeeze(1), None

        render, alpha, self.info = rasterization(
            means=params["means"],
            quats=params["quats"],
            scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]).squeeze(-1),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
        )
        if self.training:
            self.strategy.step_pre_backward(
                self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info
            )

        return self._render_outputs(render, alpha, render_mode, camera, H, W)

    def _render_mode(self) -> str:
        """What get_outputs renders: depth only when a loss or a display needs it (RGB alone is cheaper)."""
        if self.training and self.config.depth_lambda > 0:
            return "RGB+D"  # the loss divides by alpha itself (see expected_depth_squared_error)
        if self.training and not self.config.output_depth_during_training:
            return "RGB"
        return "RGB+ED"

    def _render_outputs(self, render, alpha, render_mode: str, camera: Cameras, H: int, W: int) -> Dict:
        """get_outputs' dict from the rasterized render: RGB on the background, depth as the loss and the display
        take it."""
        # One split, not two slices: its backward is one concatenation instead of zero-filled copies and a sum.
        rgb, extra = (render, None) if render_mode == "RGB" else render.split([3, 1], dim=-1)
        background = self._get_background_color()
        rgb = torch.clamp(rgb + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training and camera.metadata and "cam_idx" in camera.metadata:
            rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        outputs = {"rgb": rgb.squeeze(0), "depth": None, "accumulation": alpha.squeeze(0)}
        if render_mode == "RGB+D":
            outputs["accumulated_depth"] = extra.squeeze(0)
            # The loss forms expected depth itself; here it is only for display, when asked for.
            extra = extra / alpha.clamp(min=ALPHA_EPS) if self.config.output_depth_during_training else None
        if extra is not None:
            # Empty pixels shown at the far end, as Splatfacto does.
            outputs["depth"] = torch.where(alpha > 0, extra, extra.detach().max()).squeeze(0)
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        outputs["background"] = background
        return outputs

    def depth_unit_factor(self) -> float:
        """Multiplier from scene units to the loss's units (1, or 1 / dataparser_scale for metres)."""
        if self.config.depth_units == "scene":
            return 1.0
        return 1.0 / float(self.kwargs["metadata"]["dataparser_scale"])

    def current_depth_lambda(self) -> float:
        cfg = self.config
        return depth_lambda_at(
            self.step, cfg.depth_lambda, cfg.depth_lambda_schedule, cfg.depth_lambda_final, cfg.depth_schedule_steps
        )

    def clipped_pixels(self, batch: Dict, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Pixels whose aligned prior was clipped: `batch["depth_clipped"]`, else the image's largest targets."""
        clipped = batch.get("depth_clipped")
        if clipped is not None:
            return clipped.to(target.device).bool()
        if not self.__dict__.get("_warned_clip_fallback"):
            self._warned_clip_fallback = True
            warnings.warn(
                "supervise_clipped=False but the scene has no depth_clipped masks: leaving out the pixels whose "
                "target equals the image's largest target (within 1e-6 relative) instead"
            )
        return clipped_fallback(target, valid)

    def depth_supervision(self, batch: Dict) -> Dict[str, torch.Tensor]:
        """Depth target, supervision mask M_eff and mse loss weights (depth_lambda, the units and the normalisation
        over M_eff folded in) at the current training resolution, on the model's device.

        The datamanager leaves target and mask on the host; copying them every step would synchronise host and device
        each iteration, so each image's entry is moved and built once per resolution level and kept (targets and masks
        are fixed). Keys: target (scene units, 0 where unsupervised), weights, mask, and per form target_u (pointwise,
        in the loss's units) or target_disparity, groups, num_groups (pearson forms).
        """
        cfg = self.config
        factor = self._get_downscale_factor()
        clipped = batch.get("depth_clipped") if not cfg.supervise_clipped else None
        # The datamanager hands out the same cached tensors every epoch; other tensors make a new entry.
        key = (
            int(batch["image_idx"]),
            factor,
            batch["depth_image"].data_ptr(),
            batch["reliability_mask"].data_ptr(),
            None if clipped is None else clipped.data_ptr(),
            cfg.depth_lambda,
            cfg.depth_loss_normalization,
            cfg.depth_units,
            cfg.supervise_clipped,
            cfg.depth_loss,
            cfg.depth_patch_size,
        )
        cache = self.__dict__.setdefault("_depth_cache", {})
        if key not in cache:
            target = batch["depth_image"].to(self.device)
            valid = valid_depth(target)
            m_eff = batch["reliability_mask"].to(self.device) & valid
            if not cfg.supervise_clipped:
                m_eff = m_eff & ~self.clipped_pixels(batch, target, valid)
            target, m_eff = downscale_depth_and_mask(target, m_eff, factor)
            u = self.depth_unit_factor()
            target, weights = depth_loss_weights(target, m_eff, cfg.depth_loss_normalization, cfg.depth_lambda * u * u)
            entry = {"target": target, "weights": weights, "mask": m_eff}
            if cfg.depth_loss in POINTWISE_FORMS:
                entry["target_u"] = target * u
            else:
                entry["target_disparity"] = inverse_depth(target)
                h, w = target.shape[:2]
                if cfg.depth_loss == "patch-pearson":
                    entry["groups"], entry["num_groups"] = patch_groups(h, w, cfg.depth_patch_size, self.device)
                else:
                    entry["groups"], entry["num_groups"] = torch.zeros_like(target, dtype=torch.long), 1
            cache[key] = entry
        return cache[key]

    def depth_loss(self, outputs, batch) -> torch.Tensor:
        """The configured depth term, lambda (at the current step of its schedule) included."""
        cfg = self.config
        sup = self.depth_supervision(batch)
        lam = self.current_depth_lambda()
        acc, alpha = outputs["accumulated_depth"], outputs["accumulation"]
        if cfg.depth_loss == "mse":
            # The paper's eq. 6 through the fused node; lambda and the units are in the cached weights.
            weights = sup["weights"]
            if cfg.depth_trim > 0:
                with torch.no_grad():
                    errors = (acc / alpha.clamp(min=ALPHA_EPS) - sup["target"]) ** 2
                mask = trim_mask(errors, sup["mask"], cfg.depth_trim)
                u = self.depth_unit_factor()
                _, weights = depth_loss_weights(sup["target"], mask, cfg.depth_loss_normalization, lam * u * u)
                return expected_depth_squared_error(acc, alpha, sup["target"], weights)
            return expected_depth_squared_error(acc, alpha, sup["target"], weights, lam / cfg.depth_lambda)
        expected_depth = acc / alpha.clamp(min=ALPHA_EPS)  # gsplat's ED: 0 where nothing is rendered
        if cfg.depth_loss in POINTWISE_FORMS:
            pred = expected_depth * self.depth_unit_factor()
            loss = pointwise_depth_loss(
                cfg.depth_loss, pred, sup["target_u"], sup["mask"], cfg.depth_loss_normalization, cfg.depth_trim
            )
        else:
            loss = pearson_depth_loss(
                inverse_depth(expected_depth),
                sup["target_disparity"],
                sup["mask"],
                sup["groups"],
                sup["num_groups"],
                cfg.depth_pearson_min_pixels,
                cfg.depth_loss_normalization,
                cfg.depth_trim,
            )
        return lam * loss

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training and self.config.depth_lambda > 0:
            metrics["depth_lambda"] = self.current_depth_lambda()  # the schedule's weight, for tensorboard
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and self.config.depth_lambda > 0:
            loss_dict["depth_loss"] = self.depth_loss(outputs, batch)
        return loss_dict

    def get_training_callbacks(
        self, training_callback_attributes: TrainingCallbackAttributes
    ) -> List[TrainingCallback]:
        warn_schedule_length(self.config, training_callback_attributes.trainer)
        return super().get_training_callbacks(training_callback_attributes)

    @torch.no_grad()
    def get_image_metrics_and_images(self, outputs, batch):
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        scale = float(self.kwargs["metadata"]["dataparser_scale"])
        pred_m = outputs["depth"] / scale
        gt = batch.get("gt_depth")
        metrics.update(depth_metrics(pred_m, None if gt is None else gt / scale, self.config.max_eval_depth))
        prior_m = batch["depth_image"].to(self.device) / scale
        images.update(depth_eval_images(pred_m, prior_m, batch["reliability_mask"].to(self.device)))
        return metrics, images
