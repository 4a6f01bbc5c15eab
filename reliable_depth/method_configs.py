"""Method specifications registered with nerfstudio (`ns-train splatfacto-masked`).

Built explicitly rather than copied from `nerfstudio.configs.method_configs`: importing that module from a plugin
is circular. `splatfacto_masked_config(iterations)` stretches Splatfacto's iteration-dependent schedule (stock
splatfacto hard-codes 30k) so a 50k run decays its learning rate and stops densifying where a 30k run would,
proportionally. Both set the model's `depth_schedule_steps` (the span of the exponential depth-weight schedule) to
`iterations`: a caller that changes `max_num_iterations` for a different run length must set
`pipeline.model.depth_schedule_steps` too (a resumed run keeps the total: nerfstudio counts max_num_iterations from the
checkpoint, the schedule counts absolute steps).

Defaults: the models' depth_lambda 0.1 and depth_loss mse are the paper's. `ns-train splatfacto-masked` starts, like
stock Splatfacto, from the scene's seed points when the data has them (prepare-kitti's LiDAR PLY: ground-truth
geometry); `--pipeline.model.random-init True` is the paper's "no ground-truth depth" setting, and what the `pipeline`
and `sweep` commands default to (`--train.init random`). The study's recommended recipe is configs/recommended.yaml
(`reliable-depth sweep --config configs/recommended.yaml`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from reliable_depth.data.datamanagers import ReliableDepthFullImageDatamanagerConfig, ReliableDepthRayDataManagerConfig
from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
from reliable_depth.io import one_line_data_errors
from reliable_depth.models.evaluation import ReliableDepthPipelineConfig
from reliable_depth.models.mipnerf360_masked import MipNerf360MaskedModelConfig
from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModelConfig

one_line_data_errors()  # nerfstudio imports this module when ns-train / ns-eval / ns-viewer start

SPLATFACTO_ITERATIONS = 30000
MIPNERF360_ITERATIONS = 50000


@dataclass
class CpuFusedAdamOptimizerConfig(AdamOptimizerConfig):
    """nerfstudio's Adam, fused (one pass over each tensor) when its parameters are on the CPU.

    torch's default CPU Adam runs one tensor op after another (about 10 passes over each parameter): at 100k
    Gaussians 3.5x slower than the fused kernel. Fused is elementwise, so deterministic and thread-count
    independent, and its state dict is the same; it rounds differently from the unfused Adam (about 1 ulp). On a GPU
    torch's own default runs, as before."""

    fused: Optional[bool] = None
    """None: fused where every parameter is a floating-point CPU tensor, else torch's default."""

    def setup(self, params) -> torch.optim.Optimizer:
        params = list(params)
        kwargs = {k: v for k, v in vars(self).items() if k not in ("_target", "max_norm", "fused")}
        fused = self.fused
        if fused is None and params and all(p.device.type == "cpu" and p.is_floating_point() for p in params):
            fused = True
        return self._target(params, fused=fused, **kwargs)


def splatfacto_masked_config(iterations: int = SPLATFACTO_ITERATIONS) -> TrainerConfig:
    """Stock Splatfacto's trainer config with the masked model and shared data path, scheduled for `iterations`."""
    s = iterations / SPLATFACTO_ITERATIONS

    def steps(n: int) -> int:
        return max(1, round(n * s))

    model = SplatfactoMaskedModelConfig(
        warmup_length=steps(500),
        resolution_schedule=steps(3000),
        sh_degree_interval=steps(1000),
        stop_screen_size_at=steps(4000),
        stop_split_at=steps(15000),
        depth_schedule_steps=iterations,
    )
    return TrainerConfig(
        method_name="splatfacto-masked",
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=iterations,
        mixed_precision=False,
        pipeline=ReliableDepthPipelineConfig(
            datamanager=ReliableDepthFullImageDatamanagerConfig(
                dataparser=ReliableDepthDataParserConfig(load_3D_points=True),
                cache_images_type="uint8",
            ),
            model=model,
        ),
        optimizers={
            "means": {
                "optimizer": CpuFusedAdamOptimizerConfig(lr=1.6e-4, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=iterations),
            },
            "features_dc": {"optimizer": CpuFusedAdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
            "features_rest": {"optimizer": CpuFusedAdamOptimizerConfig(lr=0.0025 / 20, eps=1e-15), "scheduler": None},
            "opacities": {"optimizer": CpuFusedAdamOptimizerConfig(lr=0.05, eps=1e-15), "scheduler": None},
            "scales": {"optimizer": CpuFusedAdamOptimizerConfig(lr=0.005, eps=1e-15), "scheduler": None},
            "quats": {"optimizer": CpuFusedAdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
            "camera_opt": {
                "optimizer": CpuFusedAdamOptimizerConfig(lr=1e-4, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(
                    lr_final=5e-7, max_steps=iterations, warmup_steps=steps(1000), lr_pre_warmup=0
                ),
            },
            "bilateral_grid": {
                "optimizer": CpuFusedAdamOptimizerConfig(lr=2e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(
                    lr_final=1e-4, max_steps=iterations, warmup_steps=steps(1000), lr_pre_warmup=0
                ),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


splatfacto_masked = MethodSpecification(
    config=splatfacto_masked_config(),
    description="Splatfacto + aligned monocular depth prior, supervised only where a fixed reliability mask allows",
)


def mipnerf360_masked_config(iterations: int = MIPNERF360_ITERATIONS) -> TrainerConfig:
    """Mip-NeRF-360 with the shared data path (ray batches), Adam 2e-3 -> 2e-5 over `iterations` (the paper's
    log-linear decay with a 512-step warm-up)."""
    return TrainerConfig(
        method_name="mipnerf360-masked",
        steps_per_eval_batch=500,
        steps_per_eval_image=500,
        steps_per_save=2000,
        steps_per_eval_all_images=iterations,
        max_num_iterations=iterations,
        mixed_precision=True,
        pipeline=ReliableDepthPipelineConfig(
            datamanager=ReliableDepthRayDataManagerConfig(
                dataparser=ReliableDepthDataParserConfig(load_3D_points=False),
                train_num_rays_per_batch=4096,
                eval_num_rays_per_batch=4096,
            ),
            model=MipNerf360MaskedModelConfig(eval_num_rays_per_chunk=1 << 13, depth_schedule_steps=iterations),
        ),
        optimizers={
            group: {
                "optimizer": AdamOptimizerConfig(lr=2e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(
                    lr_final=2e-5, max_steps=iterations, warmup_steps=min(512, iterations // 10), lr_pre_warmup=2e-5
                ),
            }
            for group in ("proposal_networks", "fields")
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 13),
        vis="viewer",
    )


mipnerf360_masked = MethodSpecification(
    config=mipnerf360_masked_config(),
    description="Mip-NeRF-360 (contraction, IPE, proposal sampling, distortion loss) + masked depth prior",
)
