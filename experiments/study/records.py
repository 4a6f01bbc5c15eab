"""The study's records: one loader for the raw JSON of both studies (RESULTS/study_<stage>.json).

A record is the protocol's public record of one trained model (`RunResult`, its result.json) with what the study adds:
the machine that trained it, the arm (answer-kind studies), the network and fit of its depth target, its fold and
the commit, and (studies with `between` / `diagnostics`, experiments/study/extras.py) its metrics on the between
frames and its diagnostics. Its length is the RunResult's `iters`. Both studies' files hold these flat, keyed by job.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Union

from reliable_depth.decode import decode, to_plain
from reliable_depth.io import read_json
from reliable_depth.protocol.run import RunResult

STUDY_FIELDS = ("card", "arm", "prior", "fold", "commit", "job_wall_seconds", "between", "diagnostics")
"""What the study adds to a RunResult (card: the machine)."""
_RESULT_FIELDS = {f.name for f in dataclasses.fields(RunResult)}


@dataclass
class Record:
    result: RunResult
    machine: Optional[str] = None
    arm: Optional[Dict] = None
    """answer-kind: {stage, prior, option, views} of the sweep group that trained it (and its `method` where that is
    not splatfacto-masked: the model's own is result.method)."""
    prior: Optional[Dict] = None
    """The network and fit that made its depth target (reliable_depth.alignment.provenance)."""
    fold: Optional[int] = None
    commit: Optional[str] = None
    job_wall_seconds: Optional[float] = None
    between: Optional[Dict] = None
    """Its metrics on the between frames (extras.between_metrics), beside the fold views' in `metrics`."""
    diagnostics: Optional[Dict] = None
    """extras.diagnostics: Gaussian count, the RGB-only model's training-view metrics, the mask's coverage and the
    prior's error inside vs outside it."""

    @property
    def metrics(self) -> Dict:
        return self.result.metrics

    def metrics_of(self, views: str) -> Dict:
        """The metrics of one test set: "test" (the fold's views) or "between" (the skipped frames; {} if none)."""
        return self.metrics if views == "test" else (self.between or {})

    @property
    def unit(self):
        """What paired contrasts pair on: the seed, or (fold, seed) in a study with folds."""
        return self.result.seed if self.fold is None else (self.fold, self.result.seed)

    def tau_setting(self):
        """The tau a row is named by: "auto" where it was chosen per baseline, else the fixed tau (None: RGB-only)."""
        return "auto" if self.result.tau_setting == "auto" else self.result.tau

    def is_arm(self, prior: str, option: Optional[str], views: str) -> bool:
        arm = self.arm or {}
        return (arm.get("prior"), arm.get("option"), arm.get("views")) == (prior, option, views)

    def to_json(self) -> Dict:
        out = to_plain(self.result)
        out["lambda"] = out.pop("lam")
        extra = {"card": self.machine, "arm": self.arm, "prior": self.prior}
        out.update({k: v for k, v in extra.items() if v is not None})
        out.update(fold=self.fold, commit=self.commit, job_wall_seconds=self.job_wall_seconds)
        out.update({k: v for k, v in (("between", self.between), ("diagnostics", self.diagnostics)) if v is not None})
        return out


def run_result(raw: Dict, where: str) -> RunResult:
    """A RunResult from its result.json content (`lambda` for lam; the reader's own `run` path dropped)."""
    fields = {("lam" if k == "lambda" else k): v for k, v in raw.items() if k != "run"}
    return decode(RunResult, {k: v for k, v in fields.items() if k in _RESULT_FIELDS}, where)


def from_json(raw: Dict, where: str) -> Record:
    unknown = set(raw) - _RESULT_FIELDS - set(STUDY_FIELDS) - {"lambda", "run"}
    if unknown:
        raise ValueError(f"{where}: not a study record (unknown fields {sorted(unknown)})")
    return Record(
        result=run_result(raw, where),
        machine=raw.get("card"),
        arm=raw.get("arm"),
        prior=raw.get("prior"),
        fold=raw.get("fold"),
        commit=raw.get("commit"),
        job_wall_seconds=raw.get("job_wall_seconds"),
        between=raw.get("between"),
        diagnostics=raw.get("diagnostics"),
    )


Folders = Union[str, Path, Sequence[Union[str, Path]]]


def _folders(results: Folders) -> List[Path]:
    return [Path(results)] if isinstance(results, (str, Path)) else [Path(f) for f in results]


def stage_file(stage: str, results: Folders) -> Optional[Path]:
    """The first of `results` (a folder or a list, newest first) that holds the stage's file."""
    return next((p for f in _folders(results) if (p := f / f"study_{stage}.json").exists()), None)


def stage_records(stage: str, results: Folders) -> Dict[str, Record]:
    """Finished jobs of a stage, by key, from the first of `results` that has them."""
    path = stage_file(stage, results)
    jobs = read_json(path)["jobs"] if path else {}
    return {key: from_json(raw, f"{path}: jobs.{key}") for key, raw in jobs.items()}


def all_records(results: Folders) -> Dict[str, Record]:
    """Every finished job of every stage, by key (newer folders win): a job another stage ran is not rerun."""
    out: Dict[str, Record] = {}
    for folder in reversed(_folders(results)):
        for p in sorted(folder.glob("study_*.json")):
            out.update({k: from_json(raw, f"{p}: jobs.{k}") for k, raw in read_json(p).get("jobs", {}).items()})
    return out


def records_of(stages: Iterable[str], results: Folders) -> Dict[str, Record]:
    """The jobs of several stages by key, later stages over earlier ones."""
    out: Dict[str, Record] = {}
    for stage in stages:
        out.update(stage_records(stage, results))
    return out


def prior_provenance(baseline: Path) -> Dict:
    """Which network and fit made the depth target of a sweep group (its baseline folder's alignment).

    The protocol's public records do not name the alignment a model was trained against yet, so its align stage's
    record is read through protocol.graph.Records (the stage records' public reader)."""
    from reliable_depth.alignment import provenance
    from reliable_depth.protocol.graph import Records

    align = Records(Path(baseline), writable=False).get("align")
    scene = Path(baseline) / run_result(read_json(Path(baseline) / "result.json"), str(baseline)).scene_path
    return provenance(read_json(scene / align["outputs"]["depth_dir"] / "alignment.json"))


def machine() -> str:
    """The GPU (name, memory, driver) or, without one, the CPU that runs the study."""
    try:
        return subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout.strip()
    except OSError:
        import platform

        return f"no GPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def commit() -> Optional[str]:
    """The checkout's commit (+"-dirty" with uncommitted changes); None without git (a copied working tree)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=30)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=30).stdout.strip()  # fmt: skip
        return head.stdout.strip() + ("-dirty" if dirty else "")
    except OSError:
        return None
