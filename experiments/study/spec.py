"""The study configs, loaded into one dict whose `kind` says which study it is.

- "depth": the frozen depth study (configs/study_depth.yaml): stages of single sweeps, the screen's rules.
- "answer": a study with `priors` (configs/study/answer*.yaml): stages of parts per (prior, alignment option), seeds,
  and two optional axes for every stage (a stage may override either):
    folds: [0, 1, 2, 3, 4]      # fold k: the scene prepared with test offset k (scenes.fold_scene); pairs: (fold, seed)
    iters: [1000, 3000, 10000]  # training lengths (a list; a single number is one length)
  and per stage optionally `method` (the backbone, default splatfacto-masked) and `train` (merged into the study's
  `train` for that stage's sweeps, e.g. `train: {mipnerf360: {...}}`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Dict, List, Optional

import yaml

STUDY = Path("configs/study_depth.yaml")
ANSWER = Path("configs/study/answer.yaml")
RESULTS = {"depth": Path("docs/results/study"), "answer": Path("docs/results/study_answer")}
"""Where each kind's committed results are read from when --results is not given."""


def load_yaml(path: Path = STUDY) -> Dict:
    return yaml.safe_load(Path(path).read_text())


def study_kind(path: Path) -> str:
    return "answer" if "priors" in load_yaml(path) else "depth"


def load_depth(path: Path = STUDY) -> Dict:
    return {**load_yaml(path), "kind": "depth"}


def load_answer(path: Path = ANSWER, smoke: bool = False) -> Dict:
    """An answer-kind config, with the loss forms of configs/study_depth.yaml's screen (declared once, there).
    smoke: 2 forms (mse and the next), 2 seeds per stage: a CPU check of the whole chain."""
    study = {**load_yaml(path), "kind": "answer"}
    study["forms"] = [
        {k: v for k, v in f.items() if k != "lambdas"} for f in load_yaml(STUDY)["stages"]["screen"]["variants"]
    ]
    study["all_forms"] = list(study["forms"])  # a recipe from another screening may be a form the smoke leaves out
    if smoke:
        study["forms"] = study["forms"][:2]
        for spec in study["stages"].values():
            spec["seeds"] = spec["seeds"][:2]
    return study


def load(path: Path, smoke: bool = False) -> Dict:
    return load_answer(path, smoke) if study_kind(path) == "answer" else load_depth(path)


def lengths(study: Dict, stage: str, override: Optional[int] = None) -> List[int]:
    """The training lengths of a stage: --iters, else the stage's `iters`, else the study's (a number or a list)."""
    n = override or study["stages"][stage].get("iters") or study["iters"]
    return [int(x) for x in n] if isinstance(n, list) else [int(n)]


def folds(study: Dict, stage: str) -> List[Optional[int]]:
    """The folds of a stage ([None]: no fold axis, the scene's own split)."""
    return list(study["stages"][stage].get("folds", study.get("folds")) or [None])


DEFAULT_METHOD = "splatfacto-masked"


def stage_method(study: Dict, stage: str) -> str:
    """The backbone of an answer-kind stage: its `method`, else splatfacto-masked."""
    from reliable_depth.protocol.config import METHODS

    method = study["stages"][stage].get("method", DEFAULT_METHOD)
    if method not in METHODS:
        raise SystemExit(f"stage {stage}: method {method!r} is none of {', '.join(METHODS)}")
    return method


def stage_train(study: Dict, stage: str) -> Dict:
    """The stage's own `train` settings (merged into the study's `train`; {} when it has none)."""
    from reliable_depth.protocol.config import OPTION_BLOCKS, TrainConfig

    train = study["stages"][stage].get("train") or {}
    if not isinstance(train, dict):
        raise SystemExit(f"stage {stage}: train must be a mapping of train settings, not {train!r}")
    grid = {"method", "iters", "seed", "init"}  # the stage's method, length, seeds and the study's inits set these
    allowed = {f.name for f in dataclasses.fields(TrainConfig)} - grid
    bad = sorted(set(train) - allowed)
    if bad:
        allowed_text = ", ".join(sorted(allowed))
        raise SystemExit(
            f"stage {stage}: train.{bad[0]} is not a train setting a stage may set (one of {allowed_text})"
        )
    for key, value in train.items():
        if key in OPTION_BLOCKS and not isinstance(value, dict):
            raise SystemExit(f"stage {stage}: train.{key} must be a mapping of its options, not {value!r}")
    return train


def merge_train(base: Dict, extra: Dict) -> Dict:
    """`base` with `extra` over it; an option block (data, splatfacto, mipnerf360) merged field by field."""
    out = dict(base)
    for key, value in extra.items():
        out[key] = {**out[key], **value} if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def several_lengths(study: Dict) -> bool:
    """Whether the study trains at more than one length (its figure is then against the number of iterations)."""
    return len({n for stage in study["stages"] for n in lengths(study, stage)}) > 1


def narrow(study: Dict, folds: Optional[List[int]] = None, iters_scale: Optional[float] = None) -> Dict:
    """--folds: only these folds, in every stage; --iters-scale F: every length times F (at least 2 iterations), so a
    smoke run of a length study keeps its lengths apart (and its stages' records in their own sections)."""
    stages = list(study["stages"].values())
    if folds is not None:
        study["folds"] = list(folds)
        for stage in stages:
            stage.pop("folds", None)

    def scaled(n):
        return [scaled(x) for x in n] if isinstance(n, list) else max(2, round(int(n) * iters_scale))

    if iters_scale:
        for entry in [study, *stages]:
            if entry.get("iters"):
                entry["iters"] = scaled(entry["iters"])
    return study
