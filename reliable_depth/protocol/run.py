"""`run_protocol`, the one protocol that `pipeline`, every `sweep` job and `demo` call, and `run_pipeline`."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple

from reliable_depth.checkpoints import loads_shared
from reliable_depth.data.scene import Scene
from reliable_depth.decode import to_plain
from reliable_depth.io import ensure_writable_dir, read_json, relative, write_json
from reliable_depth.protocol.config import MaskConfig, PipelineConfig
from reliable_depth.protocol.graph import Log, Records, locked, output
from reliable_depth.protocol.stages import (
    At,
    align_stage,
    auto_tau_stage,
    eval_stage,
    mask_stage,
    prior_stage,
    result_stage,
    train_stage,
    validate_stage,
)


@dataclass
class RunResult:
    """What the report reads about one trained model (RUN/<model>/result.json)."""

    scene: str
    scene_path: str
    method: str
    seed: int
    init: str
    tau: Optional[float]
    lam: float
    mask_kind: Optional[str]
    mask_seed: Optional[int]
    iters: int
    metrics: Dict
    mask_fraction: Optional[float] = None
    mask_name: Optional[str] = None
    tau_setting: Optional[str] = None
    """"auto" when tau was chosen by --mask.tau auto (tau holds the choice)."""
    variant: Optional[str] = None
    model: Dict = field(default_factory=dict)
    key: Optional[str] = None
    peak_gpu_memory_bytes: Optional[int] = None
    seconds_per_iteration: Optional[float] = None
    code: Optional[Dict] = None
    """The code that trained the model (reliable_depth.io.code_identity: version and source digest)."""

    def record(self, path: Path) -> Dict:
        """result.json's content at `path` (the scene's path relative to it: a run folder moves with its scene)."""
        record = to_plain(self)
        record["lambda"] = record.pop("lam")
        record["scene_path"] = relative(self.scene_path, Path(path).parent, resolve=True)  # as stages' At.rel
        record["run"] = "."
        return record


@dataclass
class ProtocolResult:
    rgb: Dict
    rgb_eval: Dict
    align: Dict
    tau: Optional[float] = None
    auto_tau: Optional[Dict] = None
    mask: Optional[Dict] = None
    validation: Optional[Dict] = None
    supervised: Optional[Dict] = None
    supervised_eval: Optional[Dict] = None


@dataclass
class Layout:
    """Where the protocol writes: the baseline's folder (its manifest, model/, eval, result.json; shared by every job
    of a sweep group) and, for a supervised run, the run folder (its manifest, validation/) with the supervised
    model's folder (model, eval, result.json)."""

    baseline: Path
    run: Optional[Path] = None
    supervised: Optional[Path] = None

    def supervised_dir(self) -> Path:
        assert self.run is not None
        return self.supervised or self.run / "model"


def _below(path: Path, folder: Optional[Path]) -> bool:
    return folder is not None and Path(folder).resolve() in (Path(path).resolve(), *Path(path).resolve().parents)


def _speed(config_path: Path, iters: int) -> Dict:
    p = Path(config_path).parent / "timing.json"
    timing = read_json(p) if p.exists() else {}
    n = timing.get("iterations") or iters
    return {
        "peak_gpu_memory_bytes": timing.get("peak_gpu_memory_bytes"),
        "seconds_per_iteration": timing["train_and_save"] / n if "train_and_save" in timing and n else None,
        "code": timing.get("code"),
    }


def run_protocol(
    cfg: PipelineConfig,
    layout: Layout,
    log: Log = print,
    variant: Optional[str] = None,
    masks_for_group: Tuple[Tuple[float, str, int], ...] = (),
) -> ProtocolResult:
    """The protocol: prior, alignment and the RGB-only model (its evaluation and result.json) in `layout.baseline`;
    then, when `layout.run` is given, the mask, its validation, the supervised model and its evaluation.

    Each output folder is locked for the run (a second process on it stops with the holder's pid). A baseline
    outside the run folder (a sweep's shared one) is only read: its stages must be current. `masks_for_group`
    (tau, kind, seed): masks the baseline builds up front for the jobs that share it, so parallel jobs never write
    the same mask.
    """
    resolved = cfg.resolve()
    scene = Scene.at(cfg.data)
    base_dir = ensure_writable_dir(Path(layout.baseline), "output")
    shared = layout.run is not None and not _below(base_dir, layout.run)
    t = cfg.train
    with contextlib.ExitStack() as stack:
        if layout.run is not None:
            stack.enter_context(locked(ensure_writable_dir(Path(layout.run), "output")))
        stack.enter_context(locked(base_dir, shared=shared))
        base = At(scene, Records(base_dir, writable=not shared), log)
        with locked(scene.root, shared=shared, wait=True):  # one process at a time writes the scene's prior
            prior = prior_stage(base, cfg.prior, resolved.device)
            align = align_stage(base, cfg.align, prior)
        depth_dir = align["depth_dir"]
        rgb = train_stage(base, "train_rgb", t, resolved.device, base_dir / "model")
        label = read_json(scene.transforms).get("reliable_depth", {}).get("sequence", scene.root.name)
        record = dict(scene=label, scene_path=str(scene.root), method=t.method, seed=t.seed, init=t.init, iters=t.iters)
        result = ProtocolResult(rgb=rgb, rgb_eval={}, align=align)
        # The RGB-only model's readers (its evaluation, the masks, auto tau, the validation) share one load of it.
        with loads_shared():
            result.rgb_eval = eval_stage(base, "eval_rgb", rgb, base_dir)
            _rgb_result_stage(base, rgb, result.rgb_eval, record, base_dir, t.iters)
            _group_mask_stages(base, masks_for_group, t.method, rgb, depth_dir)
            if layout.run is None:
                return result
            out = Path(layout.run)
            at = At(scene, Records(out), log)
            mask_cfg = cfg.mask
            if cfg.mask.tau == "auto":
                result.auto_tau = auto_tau_stage(at, cfg.validation, rgb, depth_dir)
                mask_cfg = dataclasses.replace(cfg.mask, tau=result.auto_tau["tau"])
                log(f"       auto tau = {mask_cfg.tau:g} ({result.auto_tau['criterion']})")
            result.tau = float(mask_cfg.tau)
            result.mask = mask_stage(at, "mask", mask_cfg, t.method, rgb, depth_dir)
            result.validation = validate_stage(at, cfg.validation, result.mask, rgb, depth_dir, out)
        sup_dir = layout.supervised_dir()
        lam = cfg.supervision.lam
        result.supervised = train_stage(
            at, "train_masked", t, resolved.device, sup_dir / "model", lam, resolved.model, result.mask, depth_dir
        )
        result.supervised_eval = eval_stage(at, "eval_masked", result.supervised, sup_dir)
        sup_result = RunResult(
            tau=result.tau,
            lam=lam,
            mask_kind=cfg.mask.kind,
            mask_seed=cfg.mask.seed if cfg.mask.kind == "random" else None,
            metrics=result.supervised_eval["results"],
            mask_fraction=result.mask["fraction"],
            mask_name=result.mask["name"],
            tau_setting="auto" if cfg.mask.tau == "auto" else None,
            variant=variant,
            model=resolved.model,
            key=result.supervised["key"],
            **record,
            **_speed(output(result.supervised, "config"), t.iters),
        )
        sup_json = sup_dir / "result.json"
        result_stage(at, "result_masked", sup_result.record(sup_json), result.supervised_eval, sup_json)
    return result


def _rgb_result_stage(base: At, rgb: Dict, rgb_eval: Dict, record: Dict, base_dir: Path, iters: int) -> None:
    """The RGB-only model's result.json (lambda 0, no mask): the baseline every supervised run is compared with."""
    rgb_result = RunResult(
        tau=None,
        lam=0.0,
        mask_kind=None,
        mask_seed=None,
        metrics=rgb_eval["results"],
        key=rgb["key"],
        **record,
        **_speed(output(rgb, "config"), iters),
    )
    rgb_json = base_dir / "result.json"
    result_stage(base, "result_rgb", rgb_result.record(rgb_json), rgb_eval, rgb_json)


def _group_mask_stages(base: At, masks_for_group, method: str, rgb: Dict, depth_dir) -> None:
    """The masks of the jobs sharing this baseline, built by it up front so that parallel jobs never write one."""
    for tau, kind, seed in masks_for_group:
        cfg = MaskConfig(tau=tau, kind=kind, seed=seed)
        mask_stage(base, f"mask_{cfg.label()}", cfg, method, rgb, depth_dir)


def run_pipeline(cfg: PipelineConfig, log: Log = print) -> Dict:
    """The whole protocol for one (tau, lambda) in one run folder; returns the summary written to RUN/summary.json.

    Layout: RUN/manifest.json (mask, validation, supervised stages), RUN/rgb/ (prior, alignment and RGB-only stages:
    manifest.json, model/, eval.json, result.json), RUN/masked/ (model/, eval.json, result.json), RUN/validation/.
    """
    out = Path(cfg.output)
    res = run_protocol(cfg, Layout(baseline=out / "rgb", run=out, supervised=out / "masked"), log)
    summary = {
        "settings": to_plain(cfg),
        "tau": res.tau,
        "auto_tau": res.auto_tau,
        "alignment": res.align,
        "rgb_only": res.rgb_eval["results"],
        "masked": res.supervised_eval["results"],
        "mask": res.mask,
        "validation": res.validation,
    }
    write_json(out / "summary.json", summary)
    return summary
