"""CPU cost of one splatfacto-masked training step, old (a commit's tree) against new (this checkout), in one run.

    python -m benchmarks cpu_step [PHASE ...] --out docs/results [--old 7f8b243] [--new COMMIT] [--repeats 3]

(`--phases profile,steps,train` names the phases the same way; without any, those three run.)

The step is what `ns-train splatfacto-masked --machine.device-type cpu` runs for the recommended recipe
(configs/recommended.yaml: inverse-L1 depth term at lambda 0.1, global mask) on the bundled KITTI frames
(subsample 2, every 5th a test frame), built through `reliable_depth.protocol.training.trainer_config` exactly as the
pipeline and sweeps build it: nerfstudio's Trainer, its datamanager, callbacks (densification) and optimizers.
Scenes: 621x187 (downscale 1) and 310x93 (downscale 2); inits: Splatfacto's random init with 10,000 Gaussians and
the LiDAR seed points (60,000).

Phases (each writes OUT/cpu_step_<phase>.json; `--tables` prints the Markdown tables of OUT's JSON and runs none):

- profile: seconds of each part of a step (projection, SH, tiling/sort, compositing forward and backward, RGB loss
  with SSIM, depth term, optimizer, densification's bookkeeping), each timed alone on the inputs of a real step of
  the model after warm-up, next to the whole step; the rest of the step is autograd's and the model's glue.
- steps: seconds per step (median over the timed steps after warm-up, full resolution: num_downscales 0) and the
  process's peak RSS, old and new alternating cell by cell, each cell in a fresh process, `--repeats` rounds.
- train: one whole 1000-iteration training per side at 621x187 (random 10k; Splatfacto's default resolution
  schedule) with its test PSNR (ns-eval's computation), old and new.
- trajectory: seconds of every step of one real 1000-iteration training at 621x187 (random 10k; Splatfacto's
  resolution schedule, its densification and culling as trained), old and new: the steps phase times one fixed
  state (full resolution from step 101, the initial Gaussians), this one the steps a training really takes; the
  median per 100-step window and over the full-resolution steps, with the Gaussian count along the way.
- sensitivity: how far one training's test PSNR moves under a change far below any kernel's rounding: per seed,
  the new side trained twice, on the scene as is and on a copy whose first camera is moved by `--nudge` metres
  (1e-6: about one float32 ulp of its position); the bound on any same-seed comparison of two kernels that are not
  bit-identical. `--loss` picks what is trained (the recipe's depth loss at lambda 0.1, or rgb: RGB-only).
- long: per seed, old and new trainings of the recipe taking turns of `--chunk` steps (old: its first
  `--old-steps`), each side's end state profiled.
- jobs: trainings per hour of the recipe for each layout JOBSxTHREADS of `--layouts` (the new side).

Each side runs its own code end to end: a side's tree is this checkout (new, unless `--new COMMIT`) or a detached
`git worktree` of the commit, and each of its workers is `python -m benchmarks.cpu_step --worker JOB` run with cwd
and PYTHONPATH that tree (the job as JSON; the record is the last line of stdout; the `long` worker takes its
chunks on stdin). A commit is a side only if its own benchmarks/cpu_step.py has a worker for the phase: the
protocol dates from 4fcc2d6 (profile, steps, train; trajectory from a63d579, sensitivity 4bdd684, long 57719f9,
jobs 3279354), so b81a42b, the old side of the first records in docs/results (run by an earlier driver that ran
this file against the old tree's package), is no longer one. Machine load is recorded with each cell.
"""

from __future__ import annotations

import json
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

from benchmarks.common import run_iteration
from benchmarks.registry import Phase

REPO = Path(__file__).resolve().parents[1]
OLD_COMMIT = "7f8b243"
WORKER_SINCE = {
    "profile": "4fcc2d6", "steps": "4fcc2d6", "train": "4fcc2d6", "trajectory": "a63d579", "sensitivity": "4bdd684",
    "long": "57719f9", "jobs": "3279354",
}  # fmt: skip
"""The oldest commit whose benchmarks/cpu_step.py has a worker for each phase (the worker protocol: 4fcc2d6)."""
SIZES = {"621x187": 1, "310x93": 2}
FIRST_STEP = 101
"""Timed steps start here: past the first refinement (step 100) and with the full SH degree (3 from step 99 of a
1000-iteration schedule), as most of a training's steps are."""
INITS = {"random10k": ("random", 10_000), "lidar60k": ("lidar", 60_000)}
RECIPE_ALIGN = {"space": "disparity", "fit": "robust"}
RECIPE_LOSS = "l1"
"""configs/recommended.yaml's alignment and depth loss (lambda 0.1, global: as every phase here): the `long` phase's."""


# ---------------------------------------------------------------------------------------------- worker side


def build_scene(scene: Path, downscale: int, **align) -> Path:
    """The bundled frames as the recommended recipe's scene (subsample 2, test every 5), prior and alignment
    (`align`: align_scene's settings; configs/recommended.yaml's are RECIPE_ALIGN)."""
    from reliable_depth.alignment import align_scene
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import SplitSpec, prepare_kitti
    from reliable_depth.prior import PyDNetBackend, run_prior

    if (scene / "depth_prior").is_dir():
        return scene
    prepare_kitti(
        BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=2, test_every=5), downscale=downscale,
        max_points=60_000,
    )  # fmt: skip
    run_prior(scene, PyDNetBackend())
    align_scene(scene, **align)
    return scene


def nudged_scene(scene: Path, metres: float) -> Path:
    """A copy of `scene` whose first frame's camera is moved by `metres` along its x axis (nothing else changes)."""
    import shutil

    out = scene.with_name(f"{scene.name}_nudged{metres:g}")
    if not (out / "transforms.json").exists():
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(scene, out, symlinks=True)
        meta = json.loads((out / "transforms.json").read_text())
        meta["frames"][0]["transform_matrix"][0][3] += metres
        (out / "transforms.json").write_text(json.dumps(meta, indent=1))
    return out


def training_config(
    scene: Path, init: str, iters: int, out: Path, seed: int = 0, full_res: bool = True, loss: str = "inverse-l1"
):
    """The recipe's TrainerConfig through the protocol's own builder."""
    from reliable_depth.protocol.config import DataOptions, SplatfactoOptions, SupervisionConfig, TrainConfig
    from reliable_depth.protocol.training import trainer_config

    kind, n = INITS[init]
    train = TrainConfig(
        iters=iters, seed=seed, init=kind, random_points=n, device="cpu", save_every=10**9,
        data=DataOptions(max_seed_points=0), splatfacto=SplatfactoOptions(num_downscales=0 if full_res else None),
    )  # fmt: skip
    if loss == "rgb":  # RGB-only, as the protocol's train_rgb stage builds it
        return trainer_config(train, scene, out, "cpu")
    supervision = SupervisionConfig(lam=0.1)
    supervision.depth.depth_loss = loss
    return trainer_config(train, scene, out, "cpu", 0.1, supervision.model_settings(), None, "depth_prior")


def make_trainer(
    scene: Path, init: str, out: Path, seed: int = 0, full_res: bool = True, iters: int = 1000, loss: str = "inverse-l1"
):
    from nerfstudio.scripts.train import _set_random_seed

    config = training_config(scene, init, iters, out, seed, full_res, loss)
    config.steps_per_save = 10**9
    _set_random_seed(seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def worker_steps(job: dict) -> dict:
    import torch

    trainer = make_trainer(Path(job["scene"]), job["init"], Path(job["tmp"]) / "run")
    model = trainer.pipeline.model
    rss_before = rss_mib()
    times, cpu = [], []
    for i in range(job["warmup"] + job["steps"]):
        t, c = time.perf_counter(), time.process_time()
        run_iteration(trainer, FIRST_STEP + i)
        if i >= job["warmup"]:
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return {
        "seconds_per_step": statistics.median(times),
        "seconds_per_step_min": min(times),
        "seconds_all": times,
        "cpu_seconds_per_step": statistics.median(cpu),
        "gaussians": int(model.num_points),
        "threads": torch.get_num_threads(),
        "rss_before_steps_mib": rss_before,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _timed(fn, repeats: int) -> dict:
    """Median and minimum wall seconds and median CPU seconds (all threads) of fn after one warm-up call (the
    minimum is the least disturbed by other jobs on the machine)."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"wall": statistics.median(wall), "wall_min": min(wall), "cpu": statistics.median(cpu)}


def worker_profile(job: dict) -> dict:
    trainer = make_trainer(Path(job["scene"]), job["init"], Path(job["tmp"]) / "run")
    for i in range(job["warmup"]):
        run_iteration(trainer, FIRST_STEP + i)
    return profile_parts(trainer, FIRST_STEP + job["warmup"], job["repeats"])


def profile_parts(trainer, step: int, repeats: int) -> dict:
    """Each part of a step timed alone on the inputs of step `step` of this trainer (it steps the optimizer, so the
    training's state moves on: call it after the steps that count)."""
    pipeline, model = trainer.pipeline, trainer.pipeline.model
    whole = _timed(lambda: run_iteration(trainer, step), repeats)

    camera, batch = pipeline.datamanager.next_train(step)
    parts = {}
    parts["whole_step"] = whole
    parts["datamanager_next_train"] = _timed(lambda: pipeline.datamanager.next_train(step), repeats)
    parts["get_gt_img_x2"] = _timed(lambda: [model.get_gt_img(batch["image"]) for _ in range(2)], repeats)
    x = _raster_inputs(model, camera)
    parts.update(_projection_parts(x, repeats))
    parts.update(_tiling_composite_parts(x, repeats))
    parts.update(_loss_parts(model, camera, batch, repeats))
    parts.update(_update_parts(trainer, camera, batch, step, repeats))
    parts["gaussians"] = int(model.num_points)
    parts["sh_degree"] = x.sh_degree
    return parts


def _leaf(t):
    """A detached copy of `t` that collects its own gradient."""
    return t.detach().clone().requires_grad_()


def _raster_inputs(model, camera):
    """The rasterization's inputs as Splatfacto's get_outputs builds them (the Gaussians as fresh leaves)."""
    from types import SimpleNamespace

    import torch
    from nerfstudio.models.splatfacto import get_viewmat

    import reliable_depth.rasterizer as R

    g = model.gauss_params
    viewmat = get_viewmat(model.camera_optimizer.apply_to_camera(camera)).detach()
    K = camera.get_intrinsics_matrices()
    means, quats, scales_raw, op_raw = (_leaf(g[k]) for k in ("means", "quats", "scales", "opacities"))
    coeffs = _leaf(torch.cat((g["features_dc"][:, None, :], g["features_rest"]), dim=1))
    return SimpleNamespace(
        viewmat=viewmat, K=K, W=int(camera.width.item()), H=int(camera.height.item()), means=means, quats=quats,
        scales_raw=scales_raw, op_raw=op_raw, coeffs=coeffs,
        sh_degree=min(model.step // model.config.sh_degree_interval, model.config.sh_degree),
        # the compiled kernels, or None where they do not build or cover the call here: the torch pieces then
        compiled=R._compiled_module(means, quats, scales_raw, viewmat, K, coeffs, "pinhole", 3),
    )  # fmt: skip


def _projection_parts(x, repeats: int) -> dict:
    """Projection and SH colours, forward and forward + backward; their detached outputs go onto `x`."""
    import torch

    import reliable_depth.rasterizer as R

    compiled, viewmat, K, W, H, means = x.compiled, x.viewmat, x.K, x.W, x.H, x.means

    def projection():
        scales = torch.exp(x.scales_raw)
        if compiled is not None:
            return R.Project.apply(means, x.quats, scales, viewmat, K, W, H, 0.3, 0.01, 1e10, False, compiled)
        covars, _ = R._quat_scale_to_covar_preci(x.quats, scales, compute_covar=True, compute_preci=False, triu=False)
        return R._fully_fused_projection(means, covars, viewmat, K, W, H, eps2d=0.3, near_plane=0.01, far_plane=1e10)

    def projection_fb():
        radii, means2d, depths, conics, _ = projection()
        (means2d.sum() + depths.sum() + conics.sum()).backward()

    def sh():
        if compiled is not None:
            campos = torch.inverse(viewmat)[:, :3, 3]
            return R.SHColors.apply((x.sh_degree + 1) ** 2, x.coeffs, means, campos, compiled)
        campos = torch.inverse(viewmat)[:, None, :3, 3]
        shs = x.coeffs[None, :, : (x.sh_degree + 1) ** 2, :]
        colors = R._spherical_harmonics(x.sh_degree, means[None] - campos, shs)
        return torch.clamp_min(colors + 0.5, 0.0)

    parts = {"projection_fwd": _timed(projection, repeats), "projection_fwd_bwd": _timed(projection_fb, repeats)}
    x.radii, x.means2d, x.depths, x.conics, _ = (t.detach() if t is not None else None for t in projection())
    x.radii = x.radii.int()
    parts["sh_fwd"] = _timed(sh, repeats)
    parts["sh_fwd_bwd"] = _timed(lambda: sh().sum().backward(), repeats)
    x.colors = torch.cat([sh().detach(), x.depths[..., None]], -1)[0]
    x.opac = torch.sigmoid(x.op_raw).squeeze(-1).detach()
    return parts


def _tiling_composite_parts(x, repeats: int) -> dict:
    """Tile intersection and sort, and the compositing forward and forward + backward (tiling included)."""
    import torch

    import reliable_depth.rasterizer as R

    W, H, radii, means2d, depths, conics = x.W, x.H, x.radii, x.means2d, x.depths, x.conics
    tw, th = (W + 15) // 16, (H + 15) // 16

    def tiling():
        if x.compiled is not None:
            half = R.footprint(conics[0], x.opac, radii[0])
            return x.compiled.intersect_tiles(means2d[0], half, depths[0], 16, tw, th)
        tile_ids, gids = R.intersect_tiles(means2d[0], R.footprint(conics[0], x.opac, radii[0]), depths[0], 16, tw, th)
        return torch.bincount(tile_ids, minlength=tw * th), gids

    parts = {"tiling_sort": _timed(tiling, repeats), "intersections": int(tiling()[1].numel())}
    m2, co, cl, op = (_leaf(t) for t in (means2d[0], conics[0], x.colors, x.opac))

    def composite():
        return R.composite_tiles(m2, co, cl, op, radii[0], depths[0], W, H, 16)

    parts["composite_fwd_incl_tiling"] = _timed(composite, repeats)
    v_c, v_a = torch.rand(H, W, 4), torch.rand(H, W, 1)
    parts["composite_fwd_bwd_incl_tiling"] = _timed(lambda: torch.autograd.backward(composite(), (v_c, v_a)), repeats)
    return parts


def _loss_parts(model, camera, batch, repeats: int) -> dict:
    """The loss on a render of the right size: RGB L1 + SSIM (Splatfacto's) and the depth term."""
    import torch

    outputs = model.get_outputs(camera)
    pred = _leaf(outputs["rgb"])
    gt = model.get_gt_img(batch["image"])

    def rgb_loss():
        l1 = torch.abs(gt - pred).mean()
        sim = 1 - model.ssim(gt.permute(2, 0, 1)[None], pred.permute(2, 0, 1)[None])
        return (1 - model.config.ssim_lambda) * l1 + model.config.ssim_lambda * sim

    out_d = {"accumulated_depth": _leaf(outputs["accumulated_depth"]), "accumulation": _leaf(outputs["accumulation"])}
    return {
        "rgb_loss_fwd": _timed(rgb_loss, repeats),
        "rgb_loss_fwd_bwd": _timed(lambda: rgb_loss().backward(), repeats),
        "depth_term_fwd_bwd": _timed(lambda: model.depth_loss(out_d, batch).backward(), repeats),
    }


def _update_parts(trainer, camera, batch, step: int, repeats: int) -> dict:
    """The model's own forward + loss + backward (what autograd's glue adds on top), the optimizer, densification."""
    model = trainer.pipeline.model

    def model_fb():
        model.train()
        o = model.get_outputs(camera)
        losses = model.get_loss_dict(o, batch, model.get_metrics_dict(o, batch))
        sum(losses.values()).backward()

    parts = {"model_fwd_loss_bwd": _timed(model_fb, repeats)}
    optimizers = trainer.optimizers
    parts["optimizer_step"] = _timed(optimizers.optimizer_step_all, repeats)
    parts["zero_grad"] = _timed(optimizers.zero_grad_all, repeats)
    o = model.get_outputs(camera)
    losses = model.get_loss_dict(o, batch, model.get_metrics_dict(o, batch))
    sum(losses.values()).backward()
    strat = model.strategy
    state = {k: (v.clone() if hasattr(v, "clone") else v) for k, v in model.strategy_state.items()}

    def post_backward():
        model.strategy_state.update({k: (v.clone() if hasattr(v, "clone") else v) for k, v in state.items()})
        strat.step_post_backward(model.gauss_params, model.optimizers, model.strategy_state, step + 1,
                                 model.info, packed=False)  # fmt: skip

    parts["densification_bookkeeping"] = _timed(post_backward, repeats)
    return parts


def worker_trajectory(job: dict) -> dict:
    """Every step of one training as `Trainer.train` runs it (callbacks, iteration; no evaluation or saving)."""
    trainer = make_trainer(Path(job["scene"]), job["init"], Path(job["tmp"]) / "run", job.get("seed", 0), False,
                           job["iters"])  # fmt: skip
    model = trainer.pipeline.model
    times, downscale, gaussians = [], [], []
    for step in range(job["iters"]):
        t = time.perf_counter()
        run_iteration(trainer, step)
        times.append(time.perf_counter() - t)
        downscale.append(int(model._get_downscale_factor()))
        gaussians.append(int(model.num_points))
    full = [t for t, d in zip(times, downscale) if d == 1]
    return {
        "seconds_all": times,
        "downscale": downscale,
        "gaussians": gaussians,
        "seconds_total": sum(times),
        "median_full_resolution": statistics.median(full) if full else None,
        "full_resolution_steps": len(full),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _say(message: dict) -> None:
    """A line to the lockstep driver (`long` phase); other output on stdout is not prefixed."""
    print("@@" + json.dumps(message), flush=True)


def python_profile(trainer, first: int, steps: int, top: int = 30) -> list:
    """cProfile of `steps` training steps: the functions with the most own time (what the Python around the
    kernels costs)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for step in range(first, first + steps):
        run_iteration(trainer, step)
    prof.disable()
    stats = pstats.Stats(prof).stats
    rows = sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]
    return [
        {"function": f"{Path(f).name}:{line}:{name}", "calls": nc, "own_s": tt / steps, "cumulative_s": ct / steps}
        for (f, line, name), (_, nc, tt, ct, _) in rows
    ]


def worker_long(job: dict) -> dict:
    """One training of the recipe (configs/recommended.yaml: L1 depth term, lambda 0.1, global; Splatfacto's
    resolution schedule and densification scaled to `iters`), stepped as `Trainer.train` does, in chunks the driver
    asks for on stdin (so two sides can take turns); then, if asked, its test PSNR and a profile of the end state."""
    trainer = make_trainer(Path(job["scene"]), job["init"], Path(job["tmp"]) / "run", job["seed"], False, job["iters"],
                           job["loss"])  # fmt: skip
    model = trainer.pipeline.model
    rec = {"seconds_all": [], "cpu_seconds_all": [], "downscale": [], "gaussians": [], "rss_mib": []}
    step = 0
    _say({"ready": True})
    for line in sys.stdin:
        n = int(line)
        if n <= 0:
            break
        for _ in range(n):
            t, c = time.perf_counter(), time.process_time()
            run_iteration(trainer, step)
            rec["seconds_all"].append(time.perf_counter() - t)
            rec["cpu_seconds_all"].append(time.process_time() - c)
            rec["downscale"].append(int(model._get_downscale_factor()))
            rec["gaussians"].append(int(model.num_points))
            step += 1
        rec["rss_mib"].append([step, rss_mib()])
        _say({"step": step, "gaussians": rec["gaussians"][-1], "chunk_s": round(sum(rec["seconds_all"][-n:]), 2)})
    rec.update(steps=step, seconds_total=sum(rec["seconds_all"]), cpu_seconds_total=sum(rec["cpu_seconds_all"]))
    rec["peak_rss_mib_training"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if job.get("eval"):
        t = time.perf_counter()
        metrics = trainer.pipeline.get_average_eval_image_metrics(get_std=True)
        rec.update(psnr=metrics["psnr"], ssim=metrics["ssim"], eval_seconds=time.perf_counter() - t)
    if job.get("profile"):
        rec["profile"] = profile_parts(trainer, step, job["repeats"])
        rec["python_profile"] = python_profile(trainer, step + 1, 20)
    return rec


def _quiet(*_args) -> None:
    pass


def worker_train(job: dict) -> dict:
    """One whole training of the recipe through the protocol, then its evaluation (ns-eval's computation)."""
    from reliable_depth.protocol.training import evaluate, train

    scene, init, iters, seed = Path(job["scene"]), job["init"], job["iters"], job.get("seed", 0)
    out = Path(job["tmp"]) / "train"
    t = time.perf_counter()
    loss = job.get("loss", "inverse-l1")
    config = train(training_config(scene, init, iters, out, seed, False, loss), "cpu_step", log=_quiet)
    seconds = time.perf_counter() - t
    record = evaluate(config, out / "eval.json")
    timing = json.loads((config.parent / "timing.json").read_text())
    return {
        "seconds_total": seconds,
        "seconds_train_and_save": timing["train_and_save"],
        "psnr": record["results"]["psnr"],
        "ssim": record["results"]["ssim"],
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


WORKERS = {
    "steps": worker_steps, "profile": worker_profile, "train": worker_train, "sensitivity": worker_train,
    "jobs": worker_train, "trajectory": worker_trajectory, "long": worker_long,
}  # fmt: skip
"""The worker of each phase; a commit's phases are the `"name": worker_...` entries of its benchmarks/cpu_step.py."""


def worker(job: dict) -> dict:
    """One job of one side: its phase's record with the side, the load around it and the package that ran it."""
    import torch

    import reliable_depth

    start = os.getloadavg()
    rec = WORKERS[job["phase"]](job)
    rec.update(
        side=job["side"], size=job["size"], init=job["init"], load_average_before=start,
        load_average_after=os.getloadavg(), reliable_depth=str(Path(reliable_depth.__file__).parent),
        torch_threads=torch.get_num_threads(),
    )  # fmt: skip
    return rec


# ---------------------------------------------------------------------------------------------- driver side


def commit_tree(commit: str, where: Path) -> Path:
    """A detached `git worktree` of the commit (reused when it is there): a side's checkout."""
    dest = where / f"old_{commit}"
    if not (dest / "reliable_depth").is_dir():
        where.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(dest), commit], check=True)
    return dest


old_tree = commit_tree  # the name benchmarks.kernel_check imports


def worker_phases(commit: str) -> Optional[set]:
    """The phases the cpu_step worker of `commit` runs; None where the commit has no benchmarks/cpu_step.py."""
    show = ["git", "-C", str(REPO), "show", f"{commit}:benchmarks/cpu_step.py"]
    proc = subprocess.run(show, capture_output=True, text=True)
    return set(re.findall(r'"(\w+)": worker_\w+', proc.stdout)) if proc.returncode == 0 else None


def worker_cmd(job: dict) -> list:
    """The worker protocol: the side's own `benchmarks.cpu_step --worker JOB` (run with _worker_env, cwd its tree)."""
    return [sys.executable, "-m", "benchmarks.cpu_step", "--worker", json.dumps(job)]


def _worker_env(tree: Path, threads: Optional[int] = None) -> dict:
    """The side's tree alone on the path; with `threads`, OMP_NUM_THREADS (torch's and the kernels' threads)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    return env


def _await(proc) -> dict:
    """The next message of a lockstep worker (its other stdout lines are skipped)."""
    for line in proc.stdout:
        if line.startswith("@@"):
            return json.loads(line[2:])
    raise RuntimeError(f"lockstep worker ended (exit {proc.wait()}); see its log")


def lockstep(jobs: dict, trees: dict, limits: dict, chunk: int, work: Path, threads: Optional[int] = None,
             deadline: Optional[float] = None) -> dict:  # fmt: skip
    """Run the sides' `long` workers taking turns: `chunk` steps of one while the other waits (blocked on a read, no
    CPU), who goes first alternating each turn, each side until its step limit or, after `deadline` (time.time()),
    the turn it is in; the machine's drift is shared. Returns each side's record."""
    procs, logs = {}, {}
    for side, job in jobs.items():
        tmp = Path(tempfile.mkdtemp(dir=work))
        logs[side] = open(tmp / "worker.log", "w")  # noqa: SIM115 - closed below
        procs[side] = subprocess.Popen(
            worker_cmd(dict(job, tmp=str(tmp))), env=_worker_env(trees[side], threads), cwd=trees[side],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logs[side], text=True,
        )  # fmt: skip
    for proc in procs.values():
        _await(proc)
    done, turn = dict.fromkeys(jobs, 0), 0
    while any(done[s] < limits[s] for s in jobs) and (deadline is None or time.time() < deadline):
        said = {}
        for side in list(jobs) if turn % 2 == 0 else list(jobs)[::-1]:
            n = min(chunk, limits[side] - done[side])
            if n > 0:
                procs[side].stdin.write(f"{n}\n")
                procs[side].stdin.flush()
                said[side] = _await(procs[side])
                done[side] = said[side]["step"]
        turn += 1
        print(json.dumps({"lockstep": said, "load": os.getloadavg()}), flush=True)
    records = {}
    for side, proc in procs.items():  # one at a time: each end-of-run evaluation and profile runs alone
        out, _ = proc.communicate("0\n")
        logs[side].close()
        if proc.returncode != 0:
            raise RuntimeError(f"long worker {side} failed (exit {proc.returncode}); log {logs[side].name}")
        records[side] = json.loads(out.strip().splitlines()[-1])
    return records


def spawn(job: dict, tree: Path) -> dict:
    """One job of one side in a fresh process of that side's own worker: its record (its last line of stdout)."""
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            worker_cmd(dict(job, tmp=tmp)), env=_worker_env(tree), cwd=tree, capture_output=True, text=True
        )
    if proc.returncode != 0:
        raise RuntimeError(f"worker {job['phase']} {job['side']} ({tree}) failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def machine() -> dict:
    import torch

    model = next(
        (x.split(":", 1)[1].strip() for x in Path("/proc/cpuinfo").read_text().splitlines() if "model name" in x), ""
    )
    return {
        "cpus": os.cpu_count(), "cpu_model": model, "torch": torch.__version__, "python": platform.python_version(),
        "load_average_at_start": os.getloadavg(),
    }  # fmt: skip


def save(path: Path, data) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


PROFILE_ROWS = (
    ("whole_step", "whole step (callbacks, forward, loss, backward, optimizer)"),
    ("projection_fwd_bwd", "projection fwd + bwd"),
    ("sh_fwd_bwd", "SH colours fwd + bwd"),
    ("tiling_sort", "tile intersection + sort"),
    ("composite_fwd_incl_tiling", "compositing fwd (incl. tiling)"),
    ("composite_fwd_bwd_incl_tiling", "compositing fwd + bwd (incl. tiling)"),
    ("rgb_loss_fwd_bwd", "RGB loss (L1 + SSIM) fwd + bwd"),
    ("depth_term_fwd_bwd", "depth term fwd + bwd"),
    ("get_gt_img_x2", "ground-truth image (2 calls)"),
    ("optimizer_step", "optimizer (Adam, all groups)"),
    ("densification_bookkeeping", "densification bookkeeping (step_post_backward)"),
    ("model_fwd_loss_bwd", "model forward + loss + backward"),
)


def _records(out: Path, phase: str) -> list:
    path = out / f"cpu_step_{phase}.json"
    return json.loads(path.read_text())["records"] if path.exists() else []


def _head(columns: list, align: str) -> list:
    """A Markdown table's header and rule; align: one character per column, l or r."""
    return ["| " + " | ".join(columns) + " |", "|" + "".join("---|" if a == "l" else "---:|" for a in align)]


LONG_WINDOWS = ((0, 1000), (1000, 2000), (2000, 3000), (3000, 5000), (5000, 7500), (7500, 10000))
"""Windows of the schedule at 10,000 steps: a quarter, then half resolution, full resolution while densifying
(to 5000), then the fixed count."""


def long_tables(recs: list) -> list:
    """The `long` phase: seconds per step by window of the schedule, old and new (old: its prefix), the Gaussian count
    at each window's end, and per record its totals."""
    if not recs:
        return []
    side = {s: [r for r in recs if r["side"] == s] for s in ("old", "new")}
    cols = ["steps", "old s / step", "new s / step", "speed-up", "Gaussians at the end (new)", "downscale (new)"]
    lines = ["", *_head(cols, "lrrrrl")]
    for a, b in LONG_WINDOWS:
        med = {s: [x for r in side[s] for x in r["seconds_all"][a:b]] for s in side}
        med = {s: statistics.median(v) if v else None for s, v in med.items()}
        new = [r for r in side["new"] if len(r["seconds_all"]) >= b]
        if med["new"] is None:
            continue
        old = f"{med['old']:.4f}" if med["old"] else ""
        ratio = f"{med['old'] / med['new']:.1f}x" if med["old"] else ""
        count = statistics.median(r["gaussians"][b - 1] for r in new) if new else ""
        ds = sorted({d for r in side["new"] for d in r["downscale"][a:b]})
        lines.append(f"| {a}-{b - 1} | {old} | {med['new']:.4f} | {ratio} | {count} | {ds} |")
    cols = ["seed", "side", "steps", "seconds (steps)", "peak RSS (MiB)", "max Gaussians", "test PSNR", "load avg"]
    lines += ["", *_head(cols, "rlrrrrrl")]
    for r in recs:
        psnr = f"{r['psnr']:.3f}" if r.get("psnr") is not None else ""
        lines.append(
            f"| {r['seed']} | {r['side']} | {r['steps']} | {r['seconds_total']:.1f} | "
            f"{r['peak_rss_mib_training']:.0f} | {max(r['gaussians'])} | {psnr} | "
            f"{r['load_average_before'][0]:.1f}-{r['load_average_after'][0]:.1f} |"
        )
    return lines + profile_table([r for r in recs if "profile" in r])


def profile_table(recs: list) -> list:
    """The end states' profiles (ms, median wall of each part timed alone), one column per record."""
    if not recs:
        return []
    heads = [f"{r['side']} seed {r['seed']}, step {r['steps']}, {r['profile']['gaussians']} Gaussians" for r in recs]
    lines = ["", *_head(["ms (median wall)", *heads], "l" + "r" * len(recs))]
    for key, label in PROFILE_ROWS:
        cells = [f"{1000 * r['profile'][key]['wall']:.1f}" if key in r["profile"] else "" for r in recs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + ["| intersections | " + " | ".join(str(r["profile"]["intersections"]) for r in recs) + " |"]


def jobs_table(recs: list) -> list:
    """The `jobs` phase: trainings per hour by layout."""
    if not recs:
        return []
    cols = ["jobs x threads", "iterations", "wall (s)", "trainings / h", "per training (s)", "test PSNR (seed)", "load"]
    lines = ["", *_head(cols, "lrrrrll")]
    for r in recs:
        each = ", ".join(f"{x['seconds_total']:.0f}" for x in r["runs"])
        psnr = ", ".join(f"{x['psnr']:.3f} ({x['seed']})" for x in r["runs"])
        lines.append(
            f"| {r['layout']} | {r['iters']} | {r['wall_seconds']:.0f} | {r['trainings_per_hour']:.1f} | {each} | "
            f"{psnr} | {r['load_average_before'][0]:.1f}-{r['load_average_after'][0]:.1f} |"
        )
    return lines


def tables(out: Path) -> str:
    """Markdown tables of the phases' JSON in OUT (what docs/benchmarks.md quotes)."""
    lines = _profile_lines(_records(out, "profile")) + _steps_lines(_records(out, "steps"))
    lines += _train_lines(_records(out, "train")) + _trajectory_lines(_records(out, "trajectory"))
    lines += long_tables(_records(out, "long")) + jobs_table(_records(out, "jobs"))
    return "\n".join(lines + _sensitivity_lines(_records(out, "sensitivity")))


def _profile_lines(recs: list) -> list:
    """The `profile` phase: ms of each part, one column per side, size and init."""
    if not recs:
        return []
    lines = _head(["ms (median wall)"] + [f"{r['side']} {r['size']} {r['init']}" for r in recs], "l" + "r" * len(recs))
    for key, label in PROFILE_ROWS:
        cells = [f"{1000 * r[key]['wall']:.1f}" if key in r else "" for r in recs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + ["| intersections | " + " | ".join(str(r["intersections"]) for r in recs) + " |", ""]


def _steps_lines(recs: list) -> list:
    """The `steps` phase: old and new seconds per step (every round's timed steps pooled) and peak RSS per cell."""
    if not recs:
        return []
    cols = ["size", "init", "old s / step", "new s / step", "speed-up", "old / new peak RSS (MiB)", "load avg"]
    lines = _head(cols, "llrrrrl")
    cells = sorted({(r["size"], r["init"]) for r in recs}, key=lambda c: (-int(c[0].split("x")[0]), c[1]))
    for size, init in cells:
        side = {s: [r for r in recs if (r["size"], r["init"], r["side"]) == (size, init, s)] for s in ("old", "new")}
        if not side["old"] or not side["new"]:
            continue
        med = {s: statistics.median(x for r in side[s] for x in r["seconds_all"]) for s in side}
        rss = {s: max(r["peak_rss_mib"] for r in side[s]) for s in side}
        load = [round(r["load_average_before"][0], 1) for r in side["old"] + side["new"]]
        lines.append(
            f"| {size} | {init} | {med['old']:.3f} | {med['new']:.3f} | {med['old'] / med['new']:.1f}x | "
            f"{rss['old']:.0f} / {rss['new']:.0f} | {min(load)}-{max(load)} |"
        )
    return lines + [""]


def _train_lines(recs: list) -> list:
    """The `train` phase: each training's seconds and test metrics, and new - old PSNR per seed."""
    if not recs:
        return []
    cols = ["seed", "side", "seconds (train + save)", "test PSNR", "test SSIM", "peak RSS (MiB)", "load avg"]
    lines = _head(cols, "rlrrrrl")
    for r in recs:
        lines.append(
            f"| {r.get('seed', 0)} | {r['side']} | {r['seconds_train_and_save']:.1f} | {r['psnr']:.3f} | "
            f"{r['ssim']:.4f} | {r['peak_rss_mib']:.0f} | {r['load_average_before'][0]:.1f} |"
        )
    psnr = {(r.get("seed", 0), r["side"]): r["psnr"] for r in recs}
    diffs = [psnr[(s, "new")] - psnr[(s, "old")] for s, side in psnr if side == "new" and (s, "old") in psnr]
    if diffs:
        lines.append(
            f"\nnew - old test PSNR per seed: {', '.join(f'{d:+.3f}' for d in diffs)} "
            f"(mean {sum(diffs) / len(diffs):+.3f} dB over {len(diffs)} seed(s))"
        )
    return lines


def _trajectory_lines(recs: list) -> list:
    """The `trajectory` phase: per record its step times, then old against new per 100-step window."""
    if not recs:
        return []
    lines = ["", *_head(["round", "side", "steps", "s / step (median)", "s / step at full resolution (median)",
                         "seconds (all steps)", "Gaussians at the end", "load avg"], "rlrrrrrl")]  # fmt: skip
    for r in recs:
        lines.append(
            f"| {r.get('round', 0)} | {r['side']} | {len(r['seconds_all'])} | "
            f"{statistics.median(r['seconds_all']):.4f} | {r['median_full_resolution']:.4f} "
            f"({r['full_resolution_steps']} steps) | {r['seconds_total']:.1f} | {r['gaussians'][-1]} | "
            f"{r['load_average_before'][0]:.1f} |"
        )
    side = {s: [r for r in recs if r["side"] == s] for s in ("old", "new")}
    if not side["old"] or not side["new"]:
        return lines
    steps = min(len(r["seconds_all"]) for r in recs)  # every round's steps of a window pooled
    lines += ["", *_head(["steps", "old s / step", "new s / step", "speed-up", "downscale (new)"], "lrrrl")]
    for a in [*range(0, steps, 100), None]:
        cut = slice(a, a + 100) if a is not None else slice(0, steps)
        med = {s: statistics.median(x for r in side[s] for x in r["seconds_all"][cut]) for s in side}
        ds = sorted({d for r in side["new"] for d in r["downscale"][cut]})
        label = f"{a}-{a + 99}" if a is not None else "all"
        lines.append(f"| {label} | {med['old']:.4f} | {med['new']:.4f} | {med['old'] / med['new']:.1f}x | {ds} |")
    total = {s: statistics.median(r["seconds_total"] for r in side[s]) for s in side}
    lines.append(f"\nwhole training (median over rounds): old {total['old']:.1f} s, new {total['new']:.1f} s, "
                 f"{total['old'] / total['new']:.1f}x")  # fmt: skip
    return lines


def _sensitivity_lines(recs: list) -> list:
    """The `sensitivity` phase: per seed the test PSNR as is and with the first camera nudged."""
    if not recs:
        return []
    lines = ["", *_head(["seed", "as is: test PSNR", "first camera nudged: test PSNR", "difference (dB)"], "rrrr")]
    psnr = {(r.get("seed", 0), r["side"]): r["psnr"] for r in recs}
    for seed in sorted({s for s, _ in psnr}):
        a, b = psnr.get((seed, "new")), psnr.get((seed, "nudged"))
        if a is not None and b is not None:
            lines.append(f"| {seed} | {a:.3f} | {b:.3f} | {b - a:+.3f} |")
    return lines


# ---------------------------------------------------------------------------------------------- phases


def _seeds(args) -> list:
    return [int(s) for s in args.seeds.split(",")]


def _scenes(args, sizes) -> dict:
    """The recipe's scene at each size (built once in --work)."""
    return {size: build_scene(args.work / f"scene_ds{SIZES[size]}", SIZES[size]) for size in sizes}


def run_cells(args, phase: str, cells: list, sides: list, trees: dict, scene_of: dict, rounds: int = 1) -> list:
    """Each cell (size, init, seed) once per side and round, each in a fresh worker of the side's tree, who goes
    first alternating cell by cell and round by round; every record saved to OUT/cpu_step_<phase>.json at once."""
    records = []
    meta = {"nudge_m": args.nudge, "loss": args.loss} if phase == "sensitivity" else {"old_commit": args.old}
    for r in range(rounds):
        for k, (size, init, seed) in enumerate(cells):
            for side in sides if (r + k) % 2 == 0 else sides[::-1]:
                job = {
                    "phase": phase, "side": side, "size": size, "init": init, "scene": str(scene_of[side][size]),
                    "warmup": args.warmup, "steps": args.steps, "repeats": 5, "iters": args.iters, "round": r,
                    "seed": seed, "loss": args.loss,
                }  # fmt: skip
                rec = {"side": side, "size": size, "init": init, "seed": seed, **spawn(job, trees[side]), "round": r}
                records.append(rec)
                print(json.dumps({k: v for k, v in rec.items() if not isinstance(v, list)}), flush=True)
                save(args.out / f"cpu_step_{phase}.json", {"machine": machine(), **meta, "records": records})
    return records


def run_grid(args, phase: str) -> list:
    """`profile` and `steps`: every size x init of --sizes and --inits, old and new (steps: --repeats rounds)."""
    sizes = args.sizes.split(",")
    scenes = _scenes(args, sizes)
    cells = [(size, init, 0) for size in sizes for init in args.inits.split(",")]
    rounds = args.repeats if phase == "steps" else 1
    return run_cells(args, phase, cells, args.side_list, args.trees, {s: scenes for s in args.side_list}, rounds)


def run_trainings(args, phase: str) -> list:
    """`train` and `trajectory`: per seed one training of each side at 621x187 from random 10k (trajectory:
    --repeats rounds)."""
    scenes = _scenes(args, ["621x187"])
    cells = [("621x187", "random10k", seed) for seed in _seeds(args)]
    rounds = args.repeats if phase == "trajectory" else 1
    return run_cells(args, phase, cells, args.side_list, args.trees, {s: scenes for s in args.side_list}, rounds)


def run_sensitivity(args) -> list:
    """`sensitivity`: per seed the new side trained on the scene as is and with its first camera nudged."""
    scenes = _scenes(args, ["621x187"])
    nudged = {"621x187": nudged_scene(scenes["621x187"], args.nudge)}
    cells = [("621x187", "random10k", seed) for seed in _seeds(args)]
    trees = {"new": args.trees["new"], "nudged": args.trees["new"]}
    return run_cells(args, "sensitivity", cells, ["new", "nudged"], trees, {"new": scenes, "nudged": nudged})


def run_long(args) -> list:
    """The `long` phase: per seed, the sides' trainings in lockstep (old: its first --old-steps steps, new: all
    --iters, with its test PSNR); each side's end state profiled (--no-profile: not)."""
    scene = build_scene(args.work / "scene_recipe_ds1", 1, **RECIPE_ALIGN)
    trees, sides = args.trees, args.side_list
    limits = {"old": min(args.old_steps, args.iters), "new": args.iters}
    records = []
    for seed in _seeds(args):
        jobs = {
            side: {
                "phase": "long",
                "side": side,
                "size": "621x187",
                "init": "random10k",
                "scene": str(scene),
                "iters": args.iters,
                "seed": seed,
                "loss": RECIPE_LOSS,
                "repeats": 5,
                "eval": side == "new" or limits[side] == args.iters,
                "profile": not args.no_profile,
            }  # fmt: skip
            for side in sides
        }
        steps = {s: limits[s] for s in sides}
        deadline = time.time() + args.deadline_s if args.deadline_s else None
        for side, rec in lockstep(jobs, trees, steps, args.chunk, args.work, args.threads, deadline).items():
            records.append({"side": side, "seed": seed, "commit": _commit(trees[side]), **rec})
            save(args.out / "cpu_step_long.json", {"machine": machine(), "old_commit": args.old, "records": records})
    return records


def run_jobs(args) -> list:
    """The `jobs` phase: trainings per hour of the recipe on this machine for each layout JOBSxTHREADS of
    --layouts: that many trainings at once (the next --seeds), each a real training and evaluation through the
    protocol (what a sweep job runs) with OMP_NUM_THREADS = THREADS; layouts in the order given. The new side."""
    tree = args.trees["new"]
    scene = build_scene(args.work / "scene_recipe_ds1", 1, **RECIPE_ALIGN)
    seeds, records = _seeds(args), []
    for layout in args.layouts.split(","):
        jobs, threads = (int(x) for x in layout.split("x"))
        mine, seeds = seeds[:jobs], seeds[jobs:] + seeds[:jobs]
        load, t = os.getloadavg(), time.perf_counter()
        with tempfile.TemporaryDirectory(dir=args.work) as tmp:
            procs = [_spawn_train(tree, scene, seed, args.iters, threads, Path(tmp) / str(seed)) for seed in mine]
            runs = [dict(_finish(proc), seed=seed) for proc, seed in zip(procs, mine)]
        wall = time.perf_counter() - t
        records.append({
            "layout": layout, "jobs": jobs, "threads": threads, "iters": args.iters, "wall_seconds": wall,
            "trainings_per_hour": 3600 * jobs / wall, "runs": runs, "load_average_before": load,
            "load_average_after": os.getloadavg(), "commit": _commit(tree),
        })  # fmt: skip
        print(json.dumps({k: v for k, v in records[-1].items() if k != "runs"}), flush=True)
        save(args.out / "cpu_step_jobs.json", {"machine": machine(), "records": records})
    return records


def _spawn_train(tree: Path, scene: Path, seed: int, iters: int, threads: int, tmp: Path):
    """One `jobs` training started in the tree's own worker (not awaited)."""
    job = {"phase": "jobs", "side": "new", "size": "621x187", "init": "random10k", "scene": str(scene), "iters": iters,
           "seed": seed, "loss": RECIPE_LOSS, "tmp": str(tmp)}  # fmt: skip
    tmp.mkdir(parents=True)
    return subprocess.Popen(worker_cmd(job), env=_worker_env(tree, threads), cwd=tree, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _finish(proc) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"training failed:\n{err[-4000:]}")
    return json.loads(out.strip().splitlines()[-1])


def _commit(tree: Path) -> str:
    head = subprocess.run(["git", "-C", str(tree), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    return head + (" + uncommitted changes" if dirty else "")


def _profile(args) -> list:
    return run_grid(args, "profile")


def _steps(args) -> list:
    return run_grid(args, "steps")


def _train(args) -> list:
    return run_trainings(args, "train")


def _trajectory(args) -> list:
    return run_trainings(args, "trajectory")


PHASES = {
    "profile": Phase(_profile, "each part of a step timed alone, old and new", isolated=False),
    "steps": Phase(_steps, "seconds per step and peak RSS per size x init, old and new", isolated=False),
    "train": Phase(_train, "a whole training per seed with its test PSNR, old and new", isolated=False),
    "trajectory": Phase(_trajectory, "every step's seconds of one real training, old and new", isolated=False),
    "sensitivity": Phase(run_sensitivity, "test PSNR with the first camera nudged by --nudge (new)", isolated=False),
    "long": Phase(run_long, "--iters trainings of the recipe, old and new in turns", isolated=False),
    "jobs": Phase(run_jobs, "trainings per hour by --layouts JOBSxTHREADS (new)", isolated=False),
}
"""Every phase runs its cells in workers of their own (fresh processes of the side's tree): none needs isolating."""
DEFAULT = ["profile", "steps", "train"]


def add_arguments(ap) -> None:
    """The sides, the cells and each phase's own options."""
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results")
    ap.add_argument("--old", default=OLD_COMMIT, help="commit of the old side ('none': new side only)")
    ap.add_argument("--new", help="commit of the new side (default: this checkout as it is)")
    ap.add_argument("--sides", default="old,new")
    ap.add_argument("--sizes", default=",".join(SIZES))
    ap.add_argument("--inits", default=",".join(INITS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--iters", type=int, default=1000)
    ap.add_argument("--seeds", default="0", help="train phase: one old/new pair of trainings per seed, e.g. 0,1,2")
    ap.add_argument("--nudge", type=float, default=1e-6, help="sensitivity phase: metres the first camera moves")
    ap.add_argument(
        "--loss",
        choices=["rgb", "mse", "l1", "inverse-l1"],
        default="inverse-l1",
        help="train and sensitivity phases: the depth loss at lambda 0.1, or rgb (RGB-only, lambda 0)",
    )
    ap.add_argument("--old-steps", type=int, default=3000, help="long phase: the old side's steps (a prefix)")
    ap.add_argument("--chunk", type=int, default=100, help="long phase: steps per turn of a side")
    ap.add_argument("--no-profile", action="store_true", help="long phase: no profile of the end state")
    ap.add_argument("--threads", type=int, help="long phase: OMP_NUM_THREADS of both sides (default: inherited)")
    ap.add_argument("--deadline-s", type=float, help="long phase: end both sides (PSNR, profile) after this long")
    ap.add_argument("--layouts", default="1x2,2x1", help="jobs phase: JOBSxTHREADS, each run once, in this order")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "reliable_depth_cpu_step")
    ap.add_argument("--tables", action="store_true", help="print the Markdown tables of OUT's JSON (runs no phase)")


def check(args, parser) -> None:
    """--tables runs no phase; every side's commit must have a worker of its own for each phase it runs."""
    if args.tables:
        args.phases = []
        return
    sides = args.sides.split(",")
    if not sides or set(sides) - {"old", "new"}:
        parser.error(f"--sides {args.sides}: old, new or both")
    args.side_list = [s for s in sides if s != "old" or args.old != "none"]
    commits = {"old": args.old if "old" in args.side_list else None, "new": args.new}
    for phase in args.phases:
        for side in ["new"] if phase in ("sensitivity", "jobs") else args.side_list:
            if commits[side]:
                check_worker(parser, f"--{side} {commits[side]}", commits[side], phase)


def check_worker(parser, flag: str, commit: str, phase: str) -> None:
    """A one-line error unless `commit` is a commit here whose own benchmarks/cpu_step.py has a `phase` worker."""
    known = ["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}"]
    if subprocess.run(known, capture_output=True).returncode != 0:
        parser.error(f"{flag}: not a commit of {REPO}")
    phases = worker_phases(commit)
    if phases is None:
        parser.error(f"{flag}: predates the cpu_step worker (no benchmarks/cpu_step.py); the oldest supported commit "
                     f"is {WORKER_SINCE['profile']}")  # fmt: skip
    if phase not in phases:
        parser.error(f"{flag}: its benchmarks/cpu_step.py has no {phase} worker; the oldest commit with one is "
                     f"{WORKER_SINCE[phase]}")  # fmt: skip


def start(args) -> None:
    """The folders and each side's tree: this checkout or a `git worktree` of --new, and one of --old."""
    if args.tables:
        return
    args.work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    args.trees = {"new": commit_tree(args.new, args.work) if args.new else REPO}
    if "old" in args.side_list:
        args.trees["old"] = commit_tree(args.old, args.work)


def finish(args, results) -> int:
    """--tables: the Markdown tables of OUT's JSON."""
    if args.tables:
        print(tables(args.out))
    return 0


def main(argv=None) -> int:
    """`--worker JOB`: one job of this tree's side (the worker protocol, its record on stdout's last line); anything
    else is `python -m benchmarks cpu_step ...`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) == 2 and argv[0] == "--worker":
        print(json.dumps(worker(json.loads(argv[1]))))
        return 0
    from benchmarks import registry

    return registry.main(["cpu_step", *argv])


if __name__ == "__main__":
    sys.exit(main())
