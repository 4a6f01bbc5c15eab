"""Mip-NeRF-360 (Barron et al. 2022) as a nerfstudio model, with the reliability-masked depth prior loss.

Built from nerfstudio parts (nerfstudio has no Mip-NeRF-360; its `mipnerf` is the original mip-NeRF):
- scene contraction: `SceneContraction(order=None)`, mip-NeRF-360's L2 contraction into a ball of radius 2,
  applied to the Gaussians of each conical frustum (mean and covariance through the Jacobian);
- integrated positional encoding of those contracted Gaussians in the NeRF MLP (`NeRFField`,
  `use_integrated_encoding=True`);
- proposal MLPs resampled online (`ProposalNetworkSampler`, disparity-linear initial sampling). The sampler hands
  proposal networks positions only, so they encode contracted positions (no IPE), as nerfstudio-internals notes;
- the interlevel (online distillation) loss and the distortion loss.

Depth: the rendered expected *ray distance* is supervised with the z-depth target times the ray's direction norm
(pointwise forms); the pearson form correlates z-disparities (1/z) over each image's rays in the batch. Ray batches
have no image structure, so patch-pearson is rejected at construction.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Tuple, Type

import numpy as np
import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.encodings import NeRFEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.fields.vanilla_nerf_field import NeRFField
from nerfstudio.model_components.losses import MSELoss, distortion_loss, interlevel_loss
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler, UniformLinDispPiecewiseSampler
from nerfstudio.model_components.renderers import AccumulationRenderer, DepthRenderer, RGBRenderer
from nerfstudio.model_components.scene_colliders import NearFarCollider
from nerfstudio.models.base_model import Model, ModelConfig
from nerfstudio.utils import colormaps
from pytorch_msssim import SSIM
from torch.nn import Parameter
from torchmetrics.image import PeakSignalNoiseRatio

from reliable_depth.data.dataset import check_depth_targets
from reliable_depth.depth_options import DepthModelOptions, check_depth_loss_options, warn_schedule_length
from reliable_depth.losses import (
    clipped_fallback,
    depth_lambda_at,
    inverse_depth,
    masked_depth_mse,
    pearson_depth_loss,
    pointwise_depth_loss,
    valid_depth,
)
from reliable_depth.models.evaluation import OfflineLPIPS, depth_eval_images, depth_metrics


@dataclass
class MipNerf360MaskedModelConfig(ModelConfig, DepthModelOptions):
    """Mip-NeRF-360 with an optional masked depth prior loss."""

    _target: Type = field(default_factory=lambda: MipNerf360MaskedModel)
    near_plane: float = 0.05
    """Near plane of every ray (scene units)."""
    far_plane: float = 1000.0
    """Far plane of every ray (scene units; contraction maps everything past radius 1 into the ball)."""
    num_proposal_samples_per_ray: Tuple[int, ...] = (64, 64)
    """Samples of each proposal level (the paper: 64, 64)."""
    num_nerf_samples_per_ray: int = 32
    """Samples of the NeRF MLP (the paper: 32)."""
    proposal_mlp_num_layers: int = 4
    """Layers of each proposal MLP (the paper: 4)."""
    proposal_mlp_width: int = 256
    """Width of each proposal MLP (the paper: 256)."""
    proposal_num_frequencies: int = 10
    """Positional-encoding frequencies of the proposal MLPs (positions only)."""
    nerf_mlp_num_layers: int = 8
    """Layers of the NeRF MLP (the paper: 8)."""
    nerf_mlp_width: int = 256
    """Width of the NeRF MLP (the paper: 1024; 256 fits common GPUs and the CPU)."""
    ipe_num_frequencies: int = 16
    """Integrated positional encoding frequencies of the contracted Gaussians."""
    direction_num_frequencies: int = 4
    """View-direction encoding frequencies."""
    interlevel_loss_mult: float = 1.0
    """Weight of the proposal (online distillation) loss."""
    distortion_loss_mult: float = 0.01
    """Weight of the distortion loss (the paper: 0.01)."""
    proposal_warmup: int = 5000
    """Steps over which the proposal resampling schedule ramps up."""
    proposal_update_every: int = 5
    """Train the proposal networks every n steps once warmed up."""
    proposal_weights_anneal_slope: float = 10.0
    """Slope of the proposal-weight annealing (mip-NeRF-360 eq. 18)."""
    proposal_weights_anneal_max_num_iters: int = 1000
    """Steps of the proposal-weight annealing."""
    background_color: Literal["random", "last_sample", "black", "white"] = "last_sample"
    """Background: unbounded scenes end on the last sample."""


def frequency_encoding(num_frequencies: int) -> NeRFEncoding:
    """Mip-NeRF's octaves 2^0 .. 2^(L-1) plus the input. nerfstudio's own mipnerf passes max_freq_exp=L, which spaces
    L frequencies over 2^0 .. 2^L at non-integer exponents; L - 1 gives the paper's integer octaves."""
    return NeRFEncoding(
        in_dim=3,
        num_frequencies=num_frequencies,
        min_freq_exp=0.0,
        max_freq_exp=float(num_frequencies - 1),
        include_input=True,
    )


class MipNerf360MaskedModel(Model):
    """Mip-NeRF-360 + masked depth prior loss."""

    config: MipNerf360MaskedModelConfig

    def populate_modules(self):
        check_depth_loss_options(self.config, ray_batches=True)
        check_depth_targets(self.kwargs["metadata"], self.config.depth_lambda)
        super().populate_modules()
        self.step = 0  # the training step, set before each iteration (the depth weight's schedule reads it)
        cfg = self.config
        contraction = SceneContraction(order=None)  # None: the L2 ball, the only order valid for Gaussians
        self.field = NeRFField(
            position_encoding=frequency_encoding(cfg.ipe_num_frequencies),
            direction_encoding=frequency_encoding(cfg.direction_num_frequencies),
            base_mlp_num_layers=cfg.nerf_mlp_num_layers,
            base_mlp_layer_width=cfg.nerf_mlp_width,
            skip_connections=(cfg.nerf_mlp_num_layers // 2,),
            use_integrated_encoding=True,
            spatial_distortion=contraction,
        )
        self.proposal_networks = torch.nn.ModuleList(
            [
                NeRFField(
                    position_encoding=frequency_encoding(cfg.proposal_num_frequencies),
                    direction_encoding=NeRFEncoding(in_dim=3, num_frequencies=1, min_freq_exp=0.0, max_freq_exp=1.0),
                    base_mlp_num_layers=cfg.proposal_mlp_num_layers,
                    base_mlp_layer_width=cfg.proposal_mlp_width,
                    head_mlp_num_layers=1,
                    head_mlp_layer_width=8,
                    skip_connections=(),
                    use_integrated_encoding=False,
                    spatial_distortion=contraction,
                )
                for _ in cfg.num_proposal_samples_per_ray
            ]
        )
        self.density_fns = [net.density_fn for net in self.proposal_networks]

        def update_schedule(step):
            return np.clip(
                np.interp(step, [0, cfg.proposal_warmup], [0, cfg.proposal_update_every]), 1, cfg.proposal_update_every
            )

        self.proposal_sampler = ProposalNetworkSampler(
            num_nerf_samples_per_ray=cfg.num_nerf_samples_per_ray,
            num_proposal_samples_per_ray=cfg.num_proposal_samples_per_ray,
            num_proposal_network_iterations=len(cfg.num_proposal_samples_per_ray),
            single_jitter=True,
            update_sched=update_schedule,
            initial_sampler=UniformLinDispPiecewiseSampler(single_jitter=True),
        )
        self.collider = NearFarCollider(near_plane=cfg.near_plane, far_plane=cfg.far_plane)
        self.renderer_rgb = RGBRenderer(background_color=cfg.background_color)
        self.renderer_accumulation = AccumulationRenderer()
        self.renderer_depth = DepthRenderer(method="expected")
        self.rgb_loss = MSELoss()
        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3)
        self.lpips = OfflineLPIPS(normalize=True)

    def get_param_groups(self) -> Dict[str, List[Parameter]]:
        return {"proposal_networks": list(self.proposal_networks.parameters()), "fields": list(self.field.parameters())}

    def get_training_callbacks(
        self, training_callback_attributes: TrainingCallbackAttributes
    ) -> List[TrainingCallback]:
        n = self.config.proposal_weights_anneal_max_num_iters
        slope = self.config.proposal_weights_anneal_slope

        def set_anneal(step):
            x = np.clip(step / n, 0, 1)
            self.proposal_sampler.set_anneal(slope * x / ((slope - 1) * x + 1))

        def set_step(step):
            self.step = step

        warn_schedule_length(self.config, training_callback_attributes.trainer)
        return [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], set_step),
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], set_anneal),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.proposal_sampler.step_cb),
        ]

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, torch.Tensor]:
        ray_samples, weights_list, ray_samples_list = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        field_outputs = self.field.forward(ray_samples)
        weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
        weights_list.append(weights)
        ray_samples_list.append(ray_samples)
        outputs = {
            "rgb": self.renderer_rgb(rgb=field_outputs[FieldHeadNames.RGB], weights=weights),
            "accumulation": self.renderer_accumulation(weights=weights),
            "depth": self.renderer_depth(weights=weights, ray_samples=ray_samples),  # distance along the ray
            "directions_norm": ray_bundle.metadata["directions_norm"],
        }
        if self.training:
            outputs["weights_list"] = weights_list
            outputs["ray_samples_list"] = ray_samples_list
        for i in range(len(weights_list) - 1):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        return outputs

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        gt = batch["image"].to(self.device)
        metrics = {"psnr": self.psnr(outputs["rgb"], gt[..., :3])}
        if self.training and self.config.depth_lambda > 0:
            metrics["depth_lambda"] = self.current_depth_lambda()  # the schedule's weight, for tensorboard
        if self.training:
            metrics["distortion"] = distortion_loss(outputs["weights_list"], outputs["ray_samples_list"])
            metrics["interlevel"] = interlevel_loss(outputs["weights_list"], outputs["ray_samples_list"])
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        gt = batch["image"].to(self.device)[..., :3]
        pred_rgb, gt_rgb = self.renderer_rgb.blend_background_for_loss_computation(
            pred_image=outputs["rgb"], pred_accumulation=outputs["accumulation"], gt_image=gt
        )
        loss_dict = {"rgb_loss": self.rgb_loss(gt_rgb, pred_rgb)}
        if self.training:
            assert metrics_dict is not None
            loss_dict["interlevel_loss"] = self.config.interlevel_loss_mult * metrics_dict["interlevel"]
            loss_dict["distortion_loss"] = self.config.distortion_loss_mult * metrics_dict["distortion"]
            if self.config.depth_lambda > 0:
                loss_dict["depth_loss"] = self.depth_loss(outputs, batch)
        return loss_dict

    def current_depth_lambda(self) -> float:
        cfg = self.config
        return depth_lambda_at(
            self.step, cfg.depth_lambda, cfg.depth_lambda_schedule, cfg.depth_lambda_final, cfg.depth_schedule_steps
        )

    def depth_loss(self, outputs, batch) -> torch.Tensor:
        """The configured depth term over the batch's rays, lambda (at the current step) included.

        Pointwise forms compare ray distances (z-depth target x direction norm) in the configured units; trimming
        and the clip fallback act on the whole batch; pearson groups the rays by their image (batch["indices"]).
        """
        cfg = self.config
        z = batch["depth_image"].to(self.device)
        valid = valid_depth(z)
        m_eff = batch["reliability_mask"].to(self.device) & valid
        if not cfg.supervise_clipped:
            clipped = batch.get("depth_clipped")
            if clipped is None:
                if not self.__dict__.get("_warned_clip_fallback"):
                    self._warned_clip_fallback = True
                    warnings.warn(
                        "supervise_clipped=False but the scene has no depth_clipped masks: leaving out the rays whose "
                        "target equals the batch's largest target (within 1e-6 relative) instead"
                    )
                clipped = clipped_fallback(z, valid)
            m_eff = m_eff & ~clipped.to(self.device).bool()
        lam = self.current_depth_lambda()
        norm = outputs["directions_norm"]
        if cfg.depth_loss == "pearson":
            cams = batch["indices"][:, :1].to(self.device).long()
            loss = pearson_depth_loss(
                inverse_depth(outputs["depth"] / norm),
                inverse_depth(torch.where(m_eff, z, torch.zeros_like(z))),
                m_eff,
                cams,
                self.num_train_data,
                cfg.depth_pearson_min_pixels,
                cfg.depth_loss_normalization,
                cfg.depth_trim,
            )
            return lam * loss
        u = 1.0 if cfg.depth_units == "scene" else 1.0 / float(self.kwargs["metadata"]["dataparser_scale"])
        pred, target = outputs["depth"] * u, z * norm * u  # z-depth -> distance along the ray
        if cfg.depth_loss == "mse" and cfg.depth_trim == 0:
            return lam * masked_depth_mse(pred, target, m_eff, cfg.depth_loss_normalization)
        return lam * pointwise_depth_loss(
            cfg.depth_loss, pred, target, m_eff, cfg.depth_loss_normalization, cfg.depth_trim
        )

    @torch.no_grad()
    def get_image_metrics_and_images(self, outputs, batch):
        gt = batch["image"].to(self.device)[..., :3]
        rgb = outputs["rgb"]
        gt_c, rgb_c = torch.moveaxis(gt, -1, 0)[None], torch.moveaxis(rgb, -1, 0)[None]
        metrics = {
            "psnr": float(self.psnr(gt_c, rgb_c).item()),
            "ssim": float(self.ssim(gt_c, rgb_c)),
            "lpips": float(self.lpips(gt_c, rgb_c)),
        }
        scale = float(self.kwargs["metadata"]["dataparser_scale"])
        z_m = outputs["depth"] / outputs["directions_norm"] / scale
        gt_depth = batch.get("gt_depth")
        metrics.update(depth_metrics(z_m, None if gt_depth is None else gt_depth / scale, self.config.max_eval_depth))
        images = {
            "img": torch.cat([gt, rgb], dim=1),
            "accumulation": colormaps.apply_colormap(outputs["accumulation"]),
        }
        images.update(
            depth_eval_images(
                z_m, batch["depth_image"].to(self.device) / scale, batch["reliability_mask"].to(self.device)
            )
        )
        return metrics, images
