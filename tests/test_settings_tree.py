"""One typed settings tree down to the model: the supervised model's depth settings (`supervision.depth`), the
option blocks that replaced the dotted `overrides` (`train.data`, `train.splatfacto`, `train.mipnerf360`), the keys
they give and the migration messages of what they replaced."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from reliable_depth.depth_options import DepthLossOptions, DepthModelOptions
from reliable_depth.io import DataError
from reliable_depth.protocol.config import (
    OPTION_BLOCKS,
    MipNerf360Options,
    PipelineConfig,
    SplatfactoOptions,
    SupervisionConfig,
    TrainConfig,
    overrides_migration,
)
from reliable_depth.protocol.training import trainer_config

METHOD_OF_BLOCK = {"splatfacto": "splatfacto-masked", "mipnerf360": "mipnerf360-masked"}


def _owner(config, dotted: str):
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def _base_type(tp):
    """Optional[X] -> X, Tuple[int, ...] -> tuple: what a value of the field is."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    tp = args[0] if typing.get_origin(tp) is typing.Union else tp
    return typing.get_origin(tp) or tp


@pytest.mark.parametrize("block", sorted(OPTION_BLOCKS))
def test_every_option_field_is_a_field_of_the_same_name_and_type_where_it_is_set(block, tmp_path):
    """The blocks restate nerfstudio's field names (a typed tree cannot point into nerfstudio's classes): each one
    is pinned to its owner's field, so an upstream rename or type change fails here, not silently in a training."""
    cls = OPTION_BLOCKS[block]
    hints = typing.get_type_hints(cls)
    for method in [METHOD_OF_BLOCK[block]] if block in METHOD_OF_BLOCK else list(METHOD_OF_BLOCK.values()):
        config = trainer_config(TrainConfig(method=method, iters=10), tmp_path, tmp_path / "out", "cpu")
        for f in dataclasses.fields(cls):
            owner = _owner(config, cls.OWNER[f.name])
            assert hasattr(owner, f.name), f"{type(owner).__name__} has no field {f.name}"
            current = getattr(owner, f.name)
            if current is not None:
                assert isinstance(current, _base_type(hints[f.name])), (f.name, current)


def test_set_options_reach_the_trainer_config_and_unset_ones_keep_the_scaled_schedule(tmp_path):
    plain = trainer_config(TrainConfig(iters=3000), tmp_path, tmp_path / "a", "cpu")
    train = TrainConfig(iters=3000, splatfacto=SplatfactoOptions(num_downscales=0, refine_every=7))
    train.data.downscale_factor = 2
    config = trainer_config(train, tmp_path, tmp_path / "b", "cpu")
    model = config.pipeline.model
    assert (model.num_downscales, model.refine_every) == (0, 7)
    assert config.pipeline.datamanager.dataparser.downscale_factor == 2
    assert model.stop_split_at == plain.pipeline.model.stop_split_at == 1500  # 15000 scaled to 3000 iterations
    assert model.warmup_length == plain.pipeline.model.warmup_length


def test_the_other_methods_block_does_not_change_a_training_or_its_key(tmp_path):
    train = TrainConfig(method="splatfacto-masked", iters=10)
    other = dataclasses.replace(train, mipnerf360=MipNerf360Options(nerf_mlp_width=8))
    assert train.key_settings() == other.key_settings()
    assert vars(trainer_config(train, tmp_path, tmp_path / "a", "cpu").pipeline.model) == vars(
        trainer_config(other, tmp_path, tmp_path / "a", "cpu").pipeline.model
    )


def test_training_keys_keep_the_form_of_the_dotted_overrides(tmp_path):
    """Run folders trained before the blocks were typed stay finished: the key still names the set fields by their
    dotted TrainerConfig paths, with the other fields as before."""
    train = TrainConfig(
        method="mipnerf360-masked", iters=500, mipnerf360=MipNerf360Options(num_proposal_samples_per_ray=(48, 32))
    )
    train.mipnerf360.train_num_rays_per_batch = 1024
    settings = train.key_settings()
    assert settings["overrides"] == {
        "pipeline.datamanager.train_num_rays_per_batch": 1024,
        "pipeline.model.num_proposal_samples_per_ray": (48, 32),
    }
    skipped = {"save_every", "keep_stale", "data", "splatfacto", "mipnerf360"}
    assert set(settings) == {f.name for f in dataclasses.fields(TrainConfig)} - skipped | {"overrides"}
    assert TrainConfig().key_settings()["overrides"] == {}


def test_supervision_depth_is_copied_onto_the_model_and_names_only_what_differs(tmp_path):
    sup = SupervisionConfig(lam=0.3, depth=dataclasses.replace(DepthLossOptions(), depth_loss="l1", depth_trim=0.05))
    assert sup.model_settings() == {"depth_loss": "l1", "depth_trim": 0.05}
    config = trainer_config(TrainConfig(iters=700), tmp_path, tmp_path / "m", "cpu", sup.lam, sup.model_settings())
    model = config.pipeline.model
    assert (model.depth_loss, model.depth_trim, model.depth_lambda) == ("l1", 0.05, 0.3)
    assert model.depth_schedule_steps == 700  # the method config's, scaled to the run, not the field's default
    # The paper's MSE restated is the default: the same model, the same settings.
    assert SupervisionConfig(depth=DepthLossOptions(depth_loss="mse")).model_settings() == {}


def test_both_model_configs_take_the_shared_depth_options_from_one_class():
    from reliable_depth.models.mipnerf360_masked import MipNerf360MaskedModelConfig
    from reliable_depth.models.splatfacto_masked import SplatfactoMaskedModelConfig

    shared = {f.name for f in dataclasses.fields(DepthModelOptions)}
    assert {"depth_lambda", "depth_loss", "depth_loss_normalization", "max_eval_depth"} <= shared
    for cls in (SplatfactoMaskedModelConfig, MipNerf360MaskedModelConfig):
        assert issubclass(cls, DepthModelOptions)
        own = {name for name in cls.__dict__.get("__annotations__", {})}
        assert not own & shared, f"{cls.__name__} restates {sorted(own & shared)}"


@pytest.mark.parametrize(
    "method,edit,message",
    [
        ("mipnerf360-masked", {"depth_loss": "patch-pearson"}, r"^supervision.depth: --pipeline.model.depth-loss"),
        ("splatfacto-masked", {"depth_trim": 1.5}, r"^supervision.depth: --pipeline.model.depth-trim 1.5"),
        ("splatfacto-masked", {"depth_lambda_schedule": "exponential", "depth_lambda_final": 0.0}, "needs > 0"),
    ],
)
def test_bad_depth_settings_stop_the_pipeline_before_its_first_stage(tmp_path, method, edit, message):
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "transforms.json").write_text("{}")
    cfg = PipelineConfig(data=scene, output=tmp_path / "run", train=TrainConfig(method=method, device="cpu"))
    cfg.supervision.depth = dataclasses.replace(cfg.supervision.depth, **edit)
    with pytest.raises(DataError, match=message):
        cfg.resolve()
    assert not (tmp_path / "run").exists()


def test_a_bad_option_block_value_is_named():
    with pytest.raises(DataError, match=r"^train.splatfacto.refine_every: must be a non-negative integer"):
        TrainConfig(splatfacto=SplatfactoOptions(refine_every=-2)).check("train")
    with pytest.raises(DataError, match=r"^train.mipnerf360.num_proposal_samples_per_ray: must be"):
        TrainConfig(mipnerf360=MipNerf360Options(num_proposal_samples_per_ray=(64, True))).check("train")


def test_the_old_dotted_overrides_get_their_replacement_in_one_line():
    err = overrides_migration(
        "c.yaml",
        {
            "splatfacto-masked": {
                "pipeline.model.num_downscales": 0,
                "pipeline.datamanager.dataparser.max_seed_points": 0,
            },
            "mipnerf360-masked": {"pipeline.model.nerf_mlp_width": 64},
        },
    )
    assert str(err) == (
        "c.yaml.overrides: dotted settings are typed fields now; write train: {splatfacto: {num_downscales: 0}, "
        "data: {max_seed_points: 0}, mipnerf360: {nerf_mlp_width: 64}} instead"
    )
    unknown = overrides_migration("c.yaml", {"splatfacto-masked": {"pipeline.model.sh_degree": 1}})
    assert "'pipeline.model.sh_degree' is none of train.data, train.splatfacto, train.mipnerf360's fields" in str(
        unknown
    )


def test_the_removed_supervision_model_flag_says_what_replaced_it(tmp_path):
    exe = Path(sys.executable).with_name("reliable-depth")
    out = subprocess.run(
        [str(exe), "pipeline", "--data", str(tmp_path), "--supervision.model", "depth_loss", "l1"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "error: --supervision.model: the supervised model's depth settings are typed fields now: "
        "--supervision.depth.FIELD VALUE (e.g. --supervision.depth.depth-loss pearson --supervision.depth.depth-trim "
        "0.05; see pipeline --help)"
    ]


def test_pipeline_help_documents_the_typed_depth_and_option_fields():
    exe = Path(sys.executable).with_name("reliable-depth")
    text = subprocess.run([str(exe), "pipeline", "--help"], capture_output=True, text=True, check=True).stdout
    for flag in (
        "--supervision.depth.depth-loss",
        "--supervision.depth.depth-trim",
        "--train.splatfacto.num-downscales",
    ):
        assert flag in text
    assert "Downscales of the resolution schedule at the start" in text
