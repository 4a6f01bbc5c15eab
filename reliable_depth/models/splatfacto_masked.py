"""Splatfacto with a reliability-masked depth prior loss (the paper's Splatfacto backbone).

L = L_rgb + depth_lambda * mean over M_eff of (d_hat - d)^2, M_eff = reliability mask AND valid depth target,
where d_hat is gsplat's expected z-depth (accumulated depth, a fourth channel, over alpha) and d the aligned prior.
With depth_lambda = 0 training renders RGB only, like stock Splatfacto.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Literal, Tuple, Type, Union

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig, get_viewmat

from reliable_depth.losses import (
    ALPHA_EPS,
    depth_loss_weights,
    downscale_depth_and_mask,
    expected_depth_squared_error,
    valid_depth,
)
from reliable_depth.models.evaluation import MAX_EVAL_DEPTH, depth_eval_images, depth_metrics, offline_lpips
from reliable_depth.rasterizer import rasterization


@dataclass
class SplatfactoMaskedModelConfig(SplatfactoModelConfig):
    """Splatfacto + masked depth supervision; everything else is stock Splatfacto."""

    _target: Type = field(default_factory=lambda: SplatfactoMaskedModel)
    depth_lambda: float = 0.1
    """Weight of the masked depth loss (the paper's lambda; 0 trains RGB only)."""
    depth_loss_normalization: Literal["masked", "all"] = "masked"
    """'masked': mean over the supervised pixels M_eff; 'all': sum over M_eff divided by all pixels."""
    output_depth_during_training: bool = False
    """Render depth during training also when depth_lambda = 0 (with depth_lambda > 0 it is always rendered)."""
    max_eval_depth: float = MAX_EVAL_DEPTH
    """Ground-truth depths beyond this many metres are left out of the depth metrics (KITTI's 80 m)."""


class SplatfactoMaskedModel(SplatfactoModel):
    """Splatfacto whose loss adds the masked depth term, rendering on gsplat's CUDA kernels or the torch fallback."""

    config: SplatfactoMaskedModelConfig

    def populate_modules(self):
        seed = self.seed_points
        has_colors = seed is not None and not self.config.random_init and seed[1].shape[0] > 0
        if has_colors:
            # Splatfacto builds seed colours with .cuda(); let it initialise without them and set them here.
            self.seed_points = (seed[0], seed[1][:0])
        with offline_lpips():
            super().populate_modules()
        self.seed_points = seed
        if has_colors:
            rgb = seed[1].float() / 255
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"].data.copy_(dc)

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, list]]:
        """Splatfacto's get_outputs on any device: the same steps, with `reliable_depth.rasterization`."""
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

        if self.training and self.config.depth_lambda > 0:
            render_mode = "RGB+D"  # the loss divides by alpha itself (see expected_depth_squared_error)
        elif self.training and not self.config.output_depth_during_training:
            render_mode = "RGB"
        else:
            render_mode = "RGB+ED"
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

    def depth_supervision(self, batch: Dict) -> Tuple[torch.Tensor, torch.Tensor]:
        """Depth target and loss weights (depth_lambda and the normalisation over M_eff folded in) at the current
        training resolution, on the model's device.

        The datamanager leaves target and mask on the host; copying them every step would synchronise host and device
        each iteration, so each image's pair is moved and turned into weights once per resolution level and kept
        (targets and masks are fixed).
        """
        factor = self._get_downscale_factor()
        # The datamanager hands out the same cached tensors every epoch; other tensors make a new entry.
        key = (int(batch["image_idx"]), factor, batch["depth_image"].data_ptr(), batch["reliability_mask"].data_ptr())
        cache = self.__dict__.setdefault("_depth_cache", {})
        if key not in cache:
            target = batch["depth_image"].to(self.device)
            m_eff = batch["reliability_mask"].to(self.device) & valid_depth(target)
            target, m_eff = downscale_depth_and_mask(target, m_eff, factor)
            cfg = self.config
            cache[key] = depth_loss_weights(target, m_eff, cfg.depth_loss_normalization, cfg.depth_lambda)
        return cache[key]

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and self.config.depth_lambda > 0:
            target, weights = self.depth_supervision(batch)
            loss_dict["depth_loss"] = expected_depth_squared_error(
                outputs["accumulated_depth"], outputs["accumulation"], target, weights
            )
        return loss_dict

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
