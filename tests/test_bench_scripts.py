"""CPU smoke tests of the benchmarks (`python -m benchmarks`: its phase registry, the gpu topic with its phases,
device.sh, throughput) on the bundled frames at 155x46, packed the way benchmarks/scenes.py packs the GPU scene."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import registry
from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE

ROOT = Path(__file__).resolve().parents[1]
RUN3 = ROOT / "docs" / "results" / "gpu_bench_run3_h100.json"


@pytest.fixture(scope="session")
def packed(tmp_path_factory) -> Path:
    """The paper's sparse split of the bundled frames in benchmarks.scenes' format: LiDAR depth stored sparsely,
    PyDNet-KITTI's raw output at network resolution."""
    from benchmarks import scenes

    scene = tmp_path_factory.mktemp("packed") / "scene"
    scenes.pack_scene(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, downscale=4, max_points=800 * 16)
    return scene


def _pid(args):
    return os.getpid()


def _fails(args):
    raise RuntimeError("a phase that fails")


def _records_failure(args):
    return False  # what a gpu phase returns once it has written its error into its record


def test_registry_isolates_phases_and_runs_past_a_failing_one(capsys):
    """An isolated phase runs in another process, one that is not in this one; a phase that raises or reports
    failure is named, and the phases after it still run; --in-process keeps every phase here."""
    phases = {
        "spawned": registry.Phase(_pid, "its process id"),
        "raises": registry.Phase(_fails, "raises"),
        "reports": registry.Phase(_records_failure, "returns False", isolated=False),
        "here": registry.Phase(_pid, "its process id", isolated=False),
    }
    args = argparse.Namespace()
    results, failed = registry.run_phases(phases, list(phases), args)
    assert failed == ["raises", "reports"]
    assert results["here"] == os.getpid() and results["spawned"] not in (os.getpid(), None)
    assert "a phase that fails" in capsys.readouterr().err
    results, failed = registry.run_phases(phases, ["spawned", "here"], args, in_process=True)
    assert results == {"spawned": os.getpid(), "here": os.getpid()} and failed == []


def test_entry_point_lists_every_topic_and_refuses_unknown_names(capsys):
    assert registry.main(["--list"]) == 0
    listed = capsys.readouterr().out
    for topic in registry.TOPICS:
        assert f"\n{topic}: " in listed
    for phase in ("parity_random", "timing", "raster", "grid", "timing-only"):
        assert f"\n    {phase} " in listed
    assert registry.main(["no_such_topic"]) == 2 and "no_such_topic" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        registry.main(["cpu", "rastr"])
    assert err.value.code == 2 and "unknown phase 'rastr'" in capsys.readouterr().err


def key_paths(d, depth: int, prefix: str = "") -> set:
    """Dotted key paths of nested dicts down to `depth` levels."""
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if depth > 1 and isinstance(v, dict):
            out |= key_paths(v, depth - 1, prefix + k + ".")
    return out


def test_compare_renders_finds_and_accounts_a_real_difference():
    """The parity summary reports a difference injected into one pixel (not a threshold flip: left unexplained),
    and exactly nothing between a rasterizer and itself."""
    import torch

    from benchmarks.parity import compare_gradients, compare_renders, random_scene
    from reliable_depth.rasterizer import rasterization_torch

    def shifted(*args, **kwargs):
        colors, alphas, meta = rasterization_torch(*args, **kwargs)
        colors = colors.clone()
        colors[0, 5, 7, 1] += 0.01
        return colors, alphas, meta

    scene = random_scene(200, 48, 32, "cpu", seed=3)
    same = compare_renders(scene, 48, 32, rasterization_torch, rasterization_torch)
    assert same["rgb"]["max_abs"] == 0 and same["rgb_over_1e-3_explained"]["pixels_over"] == 0
    diff = compare_renders(scene, 48, 32, rasterization_torch, shifted)
    assert diff["rgb"]["max_abs"] == pytest.approx(0.01, rel=1e-5)
    assert diff["rgb"]["pixels_over_0.001"] == 1
    account = diff["rgb_over_1e-3_explained"]
    assert (account["pixels_over"], account["explained"]) == (1, 0)
    assert account["worst"][0]["pixel"] == [7, 5]
    assert account["max_abs_unexplained"] == pytest.approx(0.01, rel=1e-5)
    grads = compare_gradients(scene, 48, 32, rasterization_torch, rasterization_torch)
    assert all(g["max_abs"] == 0 and g["ref_max_abs"] > 0 for g in grads.values())
    assert torch.is_tensor(scene[0])


def test_parity_align_pipeline_phases_keep_the_recorded_keys(packed, tmp_path):
    """parity_random, align, pipeline and parity_checkpoint in smoke mode: each writes its record, the merged
    gpu_bench.json has run 3's keys, at least (so later runs stay comparable) and the numbers agree with the files
    behind them."""
    from reliable_depth.io import read_json

    work, out = tmp_path / "work", tmp_path / "out"
    phases = ["parity_random", "align", "pipeline", "parity_checkpoint"]
    run = ["gpu", "--in-process", "--smoke", "--scene", str(packed), "--work", str(work), "--out", str(out)]
    rc = registry.main([*run, *phases])
    assert rc == 0
    for p in phases:
        rec = read_json(out / f"{p}.json")
        assert rec["status"] == "ok" and rec["device"] == "cpu" and rec["smoke"]
    merged = read_json(out / "gpu_bench.json")
    run3 = read_json(RUN3)
    for key in ("parity_random", "align", "pipeline", "parity_checkpoint", "align_seconds_15_frames", "warmup_seconds"):
        assert key in merged, key
    assert key_paths(run3["pipeline"], 1) <= key_paths(merged["pipeline"], 1)
    assert key_paths(run3["align"], 1) == key_paths(merged["align"], 1)
    assert set(run3["pipeline"]["stage_seconds"]) - {"prior"} <= set(merged["pipeline"]["stage_seconds"])
    random_run3 = next(iter(run3["parity_random"].values()))
    assert key_paths(random_run3, 2) <= key_paths(next(iter(merged["parity_random"].values())), 2)
    assert key_paths(run3["parity_checkpoint"]["views"][0], 2) <= key_paths(merged["parity_checkpoint"]["views"][0], 2)
    assert set(merged["parity_checkpoint_gradients"]) >= {"grad_means", "grad_sh", "gaussians"}
    # The numbers are the pipeline's own records.
    pipe = merged["pipeline"]
    summary = read_json(work / "pipeline" / "summary.json")
    assert pipe["rgb_only"] == summary["rgb_only"] and pipe["masked_tau0.18"] == summary["masked"]
    assert pipe["end_to_end_over_rgb_training"] == pytest.approx(
        pipe["end_to_end_seconds"] / pipe["stage_seconds"]["train_rgb"]
    )
    assert pipe["global_tau1"] == read_json(work / "global" / "eval.json")["results"]
    assert merged["align"]["mae"] == read_json(work / "scene" / "depth_prior" / "alignment.json")["overall"]["mae"]
    assert merged["parity_checkpoint"]["source"] == "pipeline phase"
    assert len(merged["parity_checkpoint"]["views"]) == 3  # the 3 test views
    # Training on the CPU goes through the torch rasterizer, counted by the dispatcher's BACKEND_CALLS.
    assert merged["phases"]["pipeline"]["rasterizer_calls"].get("torch", 0) > 0
    assert merged["phases"]["parity_random"]["rasterizer_calls"] == {}  # the parity calls both directly
    assert merged["rasterizer_calls_total"]["torch"] == sum(
        p["rasterizer_calls"].get("torch", 0) for p in merged["phases"].values()
    )


def test_timing_and_depth_term_phases_without_the_pipeline(packed, tmp_path):
    """depth_term and timing train their own short models when no pipeline ran, and count one rasterizer call per
    timed iteration and variant."""
    from benchmarks.gpu_phases import timing
    from reliable_depth.io import read_json

    work, out = tmp_path / "work", tmp_path / "out"
    rc = registry.main(
        ["gpu", "depth_term", "timing", "--in-process", "--smoke", "--scene", str(packed), "--work", str(work)]
        + ["--out", str(out)]
    )
    assert rc == 0
    dt = read_json(out / "depth_term.json")["results"]["depth_term_cost"]
    assert dt["source"].startswith("short trainings") and dt["reps"] == 5
    assert set(key_paths(read_json(RUN3)["timing"]["densification_on"]["splatfacto (stock)"], 1)) <= set(
        read_json(out / "timing.json")["results"]["timing"]["densification_on"]["splatfacto-masked lambda=0"]
    )
    results = read_json(out / "timing.json")["results"]
    assert results["timing_mask"]["name"] == "timing_tau0.18"
    for key, (_, (iters, warmup)) in timing.PHASES.items():
        t = results["timing"][key]
        variants = [n for n in t if not n.startswith("_")]
        assert len(variants) == 3  # stock Splatfacto needs CUDA
        assert t["_rasterizer_calls_timed_steps_per_variant"] == {n: {"torch": iters - warmup} for n in variants}
        assert t["_rasterizer_calls_timed_steps"] == {"torch": 3 * (iters - warmup)}
        assert all(t[n]["vs_first"] is not None for n in variants[1:])
    assert timing.MASKED in results["profile"]


def test_shell_runs_the_named_phases_and_reports_a_failing_one(packed, tmp_path):
    """device.sh hands its arguments to the entry point, which runs each named phase in its own process, merges
    their records, and refuses an unknown phase by name."""
    env = {
        **os.environ,
        "PYTHON": sys.executable,
        "RD_BENCH_INSTALL": "0",
        "OUT": str(tmp_path / "out"),
        "RD_BENCH_WORK": str(tmp_path / "work"),
        "RD_BENCH_SCENE": str(packed),
    }
    ok = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "device.sh"), "gpu", "--smoke", "parity_random"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    merged = json.loads((tmp_path / "out" / "gpu_bench.json").read_text())
    assert list(merged["phases"]) == ["parity_random"] and "64x48_n300" in merged["parity_random"]
    bad = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "device.sh"), "gpu", "--smoke", "no_such_phase"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "unknown phase 'no_such_phase'" in bad.stderr


def test_throughput_budget_skips_what_cannot_finish():
    from benchmarks.throughput import skip_reason

    last = {"complete": True, "wall_seconds": 100.0, "jobs": [{}] * 8}
    assert skip_reason(None, 8, 0.0, 10.0) is None  # N = 1 always starts
    assert skip_reason(last, 8, 0.0, None) is None  # no budget
    assert skip_reason(last, 8, 0.0, 150.0) is None
    assert skip_reason(last, 8, 60.0, 150.0).startswith("budget")  # 60 + 100 > 150
    assert skip_reason(last, 2, 60.0, 150.0) is None  # the 2-job repeat: 25 s
    assert skip_reason({**last, "complete": False}, 8, 0.0, 1e9).startswith("budget")
    # linear: N = 8 after N = 1 is predicted at an eighth of its wall time; flat keeps the whole of it
    assert skip_reason({**last, "n": 1}, 8, 60.0, 150.0, n=8, predict="linear") is None
    assert skip_reason({**last, "n": 1}, 8, 60.0, 150.0, n=8, predict="flat").startswith("budget")


def test_throughput_smoke(packed, tmp_path):
    """python -m benchmarks throughput --smoke: 2 jobs at N = 1 and 2 plus one N = 1 repeat, through the sweep's
    executor; the PSNR differences and throughput are those of the jobs' own result.json files."""
    out, work = tmp_path / "out", tmp_path / "work"
    cmd = [sys.executable, "-m", "benchmarks", "throughput", "--smoke", "--scene", str(packed)]
    proc = subprocess.run([*cmd, "--work", str(work), "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "throughput.json").read_text())
    assert [m["label"] for m in res["measurements"]] == ["N=1", "N=1 repeat", "N=2"]
    by = {m["label"]: m for m in res["measurements"]}
    assert by["N=2"]["slots"] == 2 and by["N=1"]["slots"] == 1
    psnr_n1 = {}
    for m in res["measurements"]:
        assert m["complete"], m
        assert m["trainings_per_hour"] == pytest.approx(3600 * len(m["jobs"]) / m["wall_seconds"])
        for j in m["jobs"]:
            rec = json.loads(Path(j["result"]).read_text())
            assert rec["seed"] == j["seed"] and rec["iters"] == 10 and j["psnr"] == rec["metrics"]["psnr"]
            assert j["seconds_per_iteration"] == rec["seconds_per_iteration"] > 0
            if m["label"] == "N=1":
                psnr_n1[j["seed"]] = rec["metrics"]["psnr"]
            assert j["psnr_minus_n1"] == pytest.approx(rec["metrics"]["psnr"] - psnr_n1[j["seed"]])
    assert by["N=2"]["throughput_vs_n1"] == pytest.approx(
        by["N=2"]["trainings_per_hour"] / by["N=1"]["trainings_per_hour"]
    )
    md = (out / "throughput.md").read_text()
    assert "| N=2 | 2 |" in md and "trainings / h" in md


def test_the_sensitivity_phase_nudges_only_the_first_camera(tmp_path):
    """cpu_step's sensitivity phase trains on a copy of the scene whose first camera moved by --nudge metres."""
    from benchmarks.cpu_step import nudged_scene

    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "images" / "a.png").write_bytes(b"png")
    frames = [{"file_path": f"images/{k}.png", "transform_matrix": [[1, 0, 0, 2.5], [0, 1, 0, 0], [0, 0, 1, 0]]}
              for k in "ab"]  # fmt: skip
    (scene / "transforms.json").write_text(json.dumps({"frames": frames}))
    out = nudged_scene(scene, 1e-6)
    moved = json.loads((out / "transforms.json").read_text())["frames"]
    assert moved[0]["transform_matrix"][0][3] == 2.5 + 1e-6 != 2.5
    assert moved[1] == frames[1] and moved[0]["transform_matrix"][1:] == frames[0]["transform_matrix"][1:]
    assert (out / "images" / "a.png").read_bytes() == b"png"
    assert json.loads((scene / "transforms.json").read_text())["frames"] == frames  # the original is untouched


def test_the_sensitivity_loss_rgb_trains_what_the_protocols_rgb_stage_trains(tmp_path):
    """cpu_step --loss rgb builds the RGB-only training (lambda 0, no depth targets read), a depth loss its recipe."""
    from benchmarks.cpu_step import training_config

    rgb = training_config(tmp_path / "scene", "random10k", 50, tmp_path / "a", loss="rgb")
    l1 = training_config(tmp_path / "scene", "random10k", 50, tmp_path / "b", loss="l1")
    assert rgb.pipeline.model.depth_lambda == 0.0 and rgb.pipeline.datamanager.dataparser.depth_dir is None
    assert l1.pipeline.model.depth_lambda == 0.1 and l1.pipeline.model.depth_loss == "l1"
    assert l1.pipeline.datamanager.dataparser.depth_dir is not None


def test_the_trajectory_tables_time_the_steps_a_training_takes(tmp_path):
    """cpu_step's trajectory phase: medians per 100-step window, old against new, and over the full-resolution
    steps only (Splatfacto trains at a quarter and a half of the resolution first)."""
    from benchmarks.cpu_step import tables

    def rec(side, seconds, downscale):
        full = [t for t, d in zip(seconds, downscale) if d == 1]
        return {"side": side, "seed": 0, "seconds_all": seconds, "downscale": downscale, "gaussians": [9000, 8000],
                "seconds_total": sum(seconds), "median_full_resolution": sorted(full)[len(full) // 2],
                "full_resolution_steps": len(full), "load_average_before": [1.0]}  # fmt: skip

    downscale = [4] * 50 + [1] * 150
    records = [rec("old", [0.4] * 150 + [0.2] * 50, downscale), rec("new", [0.05] * 50 + [0.1] * 150, downscale)]
    (tmp_path / "cpu_step_trajectory.json").write_text(json.dumps({"records": records}))
    text = tables(tmp_path)
    assert "| 0-99 | 0.4000 | 0.0750 | 5.3x | [1, 4] |" in text
    assert "| 100-199 | 0.3000 | 0.1000 | 3.0x | [1] |" in text
    assert "| 0 | new | 200 | 0.1000 | 0.1000 (150 steps) | 17.5 | 8000 | 1.0 |" in text
    assert "| all | 0.4000 | 0.1000 | 4.0x | [1, 4] |" in text and "old 70.0 s, new 17.5 s, 4.0x" in text


def test_the_long_tables_split_the_schedule_and_the_old_prefix(tmp_path):
    """cpu_step's long phase: seconds per step by window of the 10,000-step schedule, old (a prefix) against new, with
    the Gaussian count at each window's end; per record its totals and test PSNR (the prefix has none)."""
    from benchmarks.cpu_step import tables

    def rec(side, steps, seconds, psnr=None):
        return {"side": side, "seed": 0, "steps": steps, "seconds_all": [seconds] * steps, "downscale": [1] * steps,
                "gaussians": list(range(1, steps + 1)), "seconds_total": seconds * steps, "psnr": psnr,
                "peak_rss_mib_training": 1000.0, "load_average_before": [1.0], "load_average_after": [2.0]}  # fmt: skip

    records = [rec("old", 3000, 0.2), rec("new", 10000, 0.05, 16.5)]
    (tmp_path / "cpu_step_long.json").write_text(json.dumps({"records": records}))
    text = tables(tmp_path)
    assert "| 0-999 | 0.2000 | 0.0500 | 4.0x | 1000 | [1] |" in text
    assert "| 5000-7499 |  | 0.0500 |  | 7500 | [1] |" in text
    assert "| 0 | new | 10000 | 500.0 | 1000 | 10000 | 16.500 | 1.0-2.0 |" in text
    assert "| 0 | old | 3000 | 600.0 | 1000 | 3000 |  | 1.0-2.0 |" in text


def test_the_cpu_executor_shares_the_cores_out(monkeypatch):
    """local-gpus without a GPU: one training per core with one thread each by default; an explicit count gets the
    cores shared out; jobs_per_gpu above 1 keeps its earlier meaning on a CPU."""
    from reliable_depth.sweep import SweepConfig, cpu_layout

    def layout(**kw):
        return cpu_layout(SweepConfig(name="s", output="o", scenes=[], **kw))

    monkeypatch.setattr("os.cpu_count", lambda: 4)
    assert layout() == (4, 1)
    assert layout(cpu_jobs=2) == (2, 2) and layout(cpu_jobs=3) == (3, 1)
    assert layout(jobs_per_gpu=2) == (2, 2)
    assert layout(cpu_jobs=1, cpu_threads=3) == (1, 3)


def test_cpu_step_refuses_a_commit_without_its_own_worker(tmp_path, capsys):
    """cpu_step's sides each run their own worker: a commit whose tree has none for the phase is refused in one line
    naming the oldest that has one (before any tree or scene is made); --phases a,b names phases as words do."""
    from benchmarks import cpu_step

    known = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", "b81a42b^{commit}"], capture_output=True)
    if known.returncode != 0:
        pytest.skip("a checkout without the history")
    assert cpu_step.worker_phases("HEAD") == set(cpu_step.PHASES) == set(cpu_step.WORKERS)
    paths = ["--work", str(tmp_path / "work"), "--out", str(tmp_path / "out")]
    for argv, words in (
        (["steps", "--old", "b81a42b"], ["--old b81a42b", "no benchmarks/cpu_step.py", "4fcc2d6"]),
        (["--phases", "train,long", "--old", "7f8b243"], ["--old 7f8b243", "no long worker", "57719f9"]),
    ):
        with pytest.raises(SystemExit) as err:
            registry.main(["cpu_step", *argv, *paths])
        message = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.value.code == 2 and all(w in message for w in words), message
    assert not (tmp_path / "work").exists()
    assert registry.main(["cpu_step", "--tables", *paths]) == 0 and not (tmp_path / "work").exists()
