"""`fits`: each prior's fit chosen again without the test frames: every (space, fit) aligned on the study's scene,
MAE and AbsRel against the LiDAR anchors of the training frames and, apart, of the test frames (anchor-weighted)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict

from experiments.study.scenes import base_scene
from experiments.study.sweeps import prior_on_this_machine
from reliable_depth.decode import decode
from reliable_depth.io import read_json, write_json

FITS = (("depth", "lsq"), ("depth", "robust"), ("disparity", "lsq"), ("disparity", "robust"))


def prior_fits(scene: Path, name: str, spec: Dict, test: set) -> Dict:
    """{space/fit: {train: {mae, abs_rel}, test: {...}}} of one prior, printed as table rows."""
    from reliable_depth.alignment import align_scene, pooled
    from reliable_depth.prior import run_prior
    from reliable_depth.protocol.config import PriorConfig

    cfg = decode(PriorConfig, prior_on_this_machine(spec["prior"], scene), f"priors.{name}.prior")
    if cfg.backend != "precomputed":
        run_prior(scene, cfg.setup("cpu"), cfg.name)
    rows = {}
    for space, fit in FITS:
        rec = align_scene(scene, cfg.folder_name(), space, fit, output=f"fits_{name}_{space}_{fit}")
        cell = {}
        for split, keep in (("train", lambda st: st not in test), ("test", lambda st: st in test)):
            fr = [{**f, "n": f["n_anchors"]} for st, f in rec["frames"].items() if keep(st) and f["status"] == "ok"]
            cell[split] = {m: v for m, v in pooled(fr).items() if m in ("mae", "abs_rel")}
        rows[f"{space}/{fit}"] = cell
        own = (space, fit) == (spec["align"].get("space"), spec["align"].get("fit"))
        print(
            f"| {name} | {space}/{fit} | {cell['train']['mae']:.3f} | {cell['train']['abs_rel']:.3f} | "
            f"{cell['test']['mae']:.3f} | {cell['test']['abs_rel']:.3f} | {'yes' if own else ''} |"
        )
    return rows


def fits(args, study: Dict) -> None:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    scene, _ = base_scene(args, study, work)
    test = {Path(f).stem for f in read_json(scene / "transforms.json")["test_filenames"]}
    out: Dict = {"scene": str(scene), "test_frames": sorted(test), "priors": {}}
    print("| prior | fit | MAE train (m) | AbsRel train | MAE test (m) | AbsRel test | the study's |")
    print("|---|---|---|---|---|---|---|")
    for name, spec in study["priors"].items():
        rows = prior_fits(scene, name, spec, test)
        best = min(rows, key=lambda k: rows[k]["train"]["mae"])
        out["priors"][name] = {"fits": rows, "lowest_train_mae": best, "study": "{space}/{fit}".format(**spec["align"])}
        print(f"\n{name}: lowest MAE on the training frames: {best} (the study's: {out['priors'][name]['study']})\n")
    if args.out:
        write_json(Path(args.out), out)
