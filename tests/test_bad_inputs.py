"""Every bad input is a DataError (exit code 2 from the CLI) naming the file or flag, raised before anything is written.

Families: calibration, poses, images, scans, split and scene values, alignment arguments, anchors, priors, masks,
checkpoints, output folders, and NaN in the JSON records. Inputs are broken in a writable copy of 6 bundled frames.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from reliable_depth import alignment
from reliable_depth.alignment import align_scene, anchor_density
from reliable_depth.checkpoints import check as check_checkpoint
from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.kitti import KittiFragment, SplitSpec, prepare_kitti
from reliable_depth.io import (
    DataError,
    ensure_writable_dir,
    json_number,
    read_image,
    write_image,
    write_json,
    write_npy,
)
from reliable_depth.masks import build_mask, check_taus, validate_masks
from reliable_depth.prior import PrecomputedBackend, PyDNetBackend, prior_key, run_prior

SPLIT = SplitSpec(subsample=1, test_every=3)  # 6 frames: 4 train, 2 test
SEQ = BUNDLED_SEQUENCE


def seq_dir(root):
    return root / "sequences" / SEQ


def cli(argv, capsys):
    """Run `reliable-depth ARGV` in this process; (exit code, stdout + stderr)."""
    from reliable_depth.cli import entrypoint

    old = sys.argv
    sys.argv = ["reliable-depth", *map(str, argv)]
    try:
        entrypoint()
        code = 0
    except SystemExit as exc:
        code = exc.code
    finally:
        sys.argv = old
    out = capsys.readouterr()
    return code, out.out + out.err


def assert_refused(kitti_root, out, match, split=SPLIT):
    with pytest.raises(DataError, match=match):
        prepare_kitti(kitti_root, SEQ, out, split)
    assert not out.exists()  # checked before anything is written


# --- calibration ---------------------------------------------------------------------------------------------------


def test_nan_in_calib(tmp_path, kitti_copy, capsys):
    path = seq_dir(kitti_copy) / "calib.txt"
    lines = path.read_text().splitlines()
    p2 = next(i for i, line in enumerate(lines) if line.startswith("P2"))
    values = lines[p2].split()
    values[1] = "nan"  # fx
    lines[p2] = " ".join(values)
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "s"
    assert_refused(kitti_copy, out, rf"calib.txt:{p2 + 1}: P2 holds NaN or inf")
    code, text = cli(
        ["prepare-kitti", "--kitti-root", kitti_copy, "--sequence", SEQ, "--test-every", 3, "--output", out], capsys
    )
    assert code == 2 and f"calib.txt:{p2 + 1}: P2 holds NaN" in text and "Traceback" not in text
    assert not out.exists()


def test_singular_p2(tmp_path, kitti_copy):
    path = seq_dir(kitti_copy) / "calib.txt"
    text = "\n".join(
        "P2: " + " ".join(["0"] * 12) if line.startswith("P2") else line for line in path.read_text().splitlines()
    )
    path.write_text(text)
    assert_refused(kitti_copy, tmp_path / "s", r"calib.txt:\d: P2's intrinsics .* singular")


# --- poses ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "row, match",
    [
        ("1 0 0 nan 0 1 0 0 0 0 1 0", r"{}.txt:3: pose holds NaN or inf"),
        ("1 0 0 x7 0 1 0 0 0 0 1 0", r"{}.txt:3: not a row of numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1", r"{}.txt:3: expected 12 numbers per line, got 11"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", r"{}.txt:3: the pose's left 3x3 block is not a rotation"),
    ],
)
def test_bad_pose_row(tmp_path, kitti_copy, row, match):
    path = kitti_copy / "poses" / f"{SEQ}.txt"
    lines = path.read_text().splitlines()
    lines[2] = row
    path.write_text("\n".join(lines) + "\n")
    assert_refused(kitti_copy, tmp_path / "s", match.format(SEQ))


# --- images --------------------------------------------------------------------------------------------------------


def test_truncated_image(tmp_path, kitti_copy):
    path = seq_dir(kitti_copy) / "image_2" / "000003.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert_refused(kitti_copy, tmp_path / "s", r"image_2/000003.png: not a readable image \(.*truncated")
    with pytest.raises(DataError, match="000003.png: not a readable image"):
        read_image(path)  # what the prior stage reads images with


def test_missing_image_is_named_not_blamed_on_a_scan(tmp_path, kitti_copy):
    (seq_dir(kitti_copy) / "image_2" / "000002.png").unlink()
    assert_refused(kitti_copy, tmp_path / "s", r"image_2/000002.png: image missing \(found 000003.png in its place")


# --- scans ---------------------------------------------------------------------------------------------------------


def test_scan_of_odd_size(tmp_path, kitti_copy):
    path = seq_dir(kitti_copy) / "velodyne" / "000001.bin"
    path.write_bytes(path.read_bytes()[:1001])
    assert_refused(kitti_copy, tmp_path / "s", r"velodyne/000001.bin: 1001 bytes is not a whole number of Velodyne")


# --- split and scene values (CLI flags and sweep YAML fields) ------------------------------------------------------


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--test-every", 1], "--test-every must be an integer >= 2, got 1"),
        (["--downscale", 0], "--downscale must be an integer >= 1, got 0"),
        (["--subsample", 0], "--subsample must be an integer >= 1, got 0"),
        (["--test-every", 50], "--test-every 50: no test frame among the 3 kept frames"),
    ],
)
def test_prepare_kitti_values(tmp_path, kitti_copy, capsys, flags, match):
    out = tmp_path / "s"
    argv = ["prepare-kitti", "--kitti-root", kitti_copy, "--sequence", SEQ, "--output", out]
    code, text = cli(argv + flags, capsys)
    assert code == 2 and match in text and "Traceback" not in text
    assert not out.exists()


def test_kitti_fragment_checks_its_fields():
    """What a sweep YAML's scenes[].kitti becomes: `kitti.downscale: 0` is refused where the fragment is built."""
    with pytest.raises(DataError, match="--downscale must be an integer >= 1, got 0"):
        KittiFragment(root=BUNDLED_ROOT, sequence=SEQ, downscale=0)
    with pytest.raises(DataError, match="--voxel-size must be a finite number >= 0"):
        KittiFragment(root=BUNDLED_ROOT, sequence=SEQ, voxel_size=float("nan"))
    with pytest.raises(DataError, match="--test-every must be an integer >= 2"):
        KittiFragment(root=BUNDLED_ROOT, sequence=SEQ, test_every=1)


# --- alignment arguments and anchors -------------------------------------------------------------------------------


def synthetic_scene(tmp_path, n_frames=3, anchors_per_frame=None, shape=(30, 40)):
    """Random images, LiDAR-like anchors of a known depth, and a finished raw prior (an exact depth-space match)."""
    scene = tmp_path / "scene"
    rng = np.random.default_rng(0)
    frames, maps = [], tmp_path / "maps"
    maps.mkdir()
    for i in range(n_frames):
        stem = f"{i:06d}"
        depth = rng.uniform(3, 60, shape)
        keep = rng.random(shape) < 0.3
        if anchors_per_frame is not None:
            keep = np.zeros(shape, bool)
            keep.flat[rng.choice(keep.size, anchors_per_frame[i], replace=False)] = True
        write_image(scene / "images" / f"{stem}.png", rng.integers(0, 256, (*shape, 3), dtype=np.uint8))
        write_npy(scene / "lidar_depth" / f"{stem}.npy", np.where(keep, depth, 0).astype(np.float32))
        np.save(maps / f"{stem}.npy", ((depth - 1.0) / 2.0).astype(np.float32))
        frames.append({"file_path": f"images/{stem}.png"})
    write_json(scene / "transforms.json", {"frames": frames})
    run_prior(scene, PrecomputedBackend(maps, "depth"), name="pre")
    return scene


@pytest.mark.parametrize("value", [-5, 0, "nan"])
def test_align_max_depth(tmp_path, capsys, value):
    scene = synthetic_scene(tmp_path)
    code, text = cli(["align", "--data", scene, "--max-depth", value], capsys)
    assert code == 2 and "--max-depth must be a finite number of metres > 0" in text
    assert not (scene / "depth_prior").exists()


def test_align_and_density_num_anchors(tmp_path, capsys):
    scene = synthetic_scene(tmp_path)
    code, text = cli(["align", "--data", scene, "--num-anchors", -3], capsys)
    assert code == 2 and "--num-anchors must be an integer >= 10" in text and "Traceback" not in text
    assert not (scene / "depth_prior").exists()
    with pytest.raises(DataError, match="anchor count must be an integer >= 10"):
        anchor_density(scene, counts=(None, 5))
    with pytest.raises(DataError, match="--output lidar_depth: would overwrite the anchors"):
        align_scene(scene, output="lidar_depth")


def test_frames_with_too_few_anchors_are_not_ok(tmp_path):
    """Two or three anchors fit a line exactly (MAE 0): such a frame is flagged, not reported as a perfect fit."""
    scene = synthetic_scene(tmp_path, anchors_per_frame=[3, 2, 200])
    rec = align_scene(scene)
    frames = rec["frames"]
    n = alignment.MIN_FIT_ANCHORS
    assert frames["000000"]["status"] == f"fewer than {n} anchors (3)"
    assert frames["000001"]["status"] == f"fewer than {n} anchors (2)"
    assert frames["000002"]["status"] == "ok" and rec["overall"]["frames_ok"] == 1
    assert frames["000000"]["mae"] is None  # not 0.0
    assert not np.load(scene / "depth_prior" / "000000.npy").any()  # an all-invalid map


def test_nan_prior_at_anchor_pixels_names_the_cause(tmp_path):
    scene = synthetic_scene(tmp_path)
    path = scene / "priors" / "pre" / "000001.npy"
    raw = np.load(path)
    anchors = np.load(scene / "lidar_depth" / "000001.npy") > 0
    raw[np.nonzero(anchors)[0][:4], np.nonzero(anchors)[1][:4]] = np.nan
    np.save(path, raw)
    rec = align_scene(scene)
    status = rec["frames"]["000001"]["status"]
    assert status.startswith("non-finite prior values (NaN or inf at 4 of") and "constant" not in status
    assert rec["frames"]["000000"]["status"] == "ok"
    saved = json.loads((scene / "depth_prior" / "alignment.json").read_text())  # valid JSON, n/a as null
    assert saved["frames"]["000001"]["mae"] is None


def test_bad_anchor_values(tmp_path):
    scene = synthetic_scene(tmp_path)
    a = np.load(scene / "lidar_depth" / "000002.npy")
    a[0, 0] = np.inf
    np.save(scene / "lidar_depth" / "000002.npy", a)
    with pytest.raises(DataError, match=r"lidar_depth/000002.npy: 1 anchor values are NaN, inf or negative"):
        align_scene(scene)
    assert not (scene / "depth_prior").exists()


# --- priors --------------------------------------------------------------------------------------------------------


def test_reprepared_scene_recomputes_its_prior(tmp_path, kitti_copy):
    """Another fragment prepared into the same folder: every map is recomputed, none of the old ones reused."""
    scene = tmp_path / "s"
    prepare_kitti(kitti_copy, SEQ, scene, SPLIT)
    first = run_prior(scene, PyDNetBackend(threads=1))
    assert len(first.computed) == 6
    key_first = prior_key(scene, "pydnet")
    # The same stems from six other real frames (10..15) of the bundled sequence.
    src = seq_dir(BUNDLED_ROOT)
    for i in range(6):
        for sub, ext in (("image_2", "png"), ("velodyne", "bin")):
            shutil.copy(src / sub / f"{10 + i:06d}.{ext}", seq_dir(kitti_copy) / sub / f"{i:06d}.{ext}")
    lines = (BUNDLED_ROOT / "poses" / f"{SEQ}.txt").read_text().splitlines()[10:16]
    (kitti_copy / "poses" / f"{SEQ}.txt").write_text("\n".join(lines) + "\n")
    prepare_kitti(kitti_copy, SEQ, scene, SPLIT)
    with pytest.raises(DataError, match=r"priors/pydnet/0000\d\d.npy: stale map, its image"):
        prior_key(scene, "pydnet")
    with pytest.raises(DataError, match="stale map"):
        align_scene(scene)  # the old maps are never aligned against the new images
    again = run_prior(scene, PyDNetBackend(threads=1))
    assert len(again.computed) == 6 and not again.skipped
    assert prior_key(scene, "pydnet") != key_first
    fresh = run_prior(scene, PyDNetBackend(threads=1), name="fresh")
    for stem in fresh.computed:
        assert np.array_equal(np.load(again.folder / f"{stem}.npy"), np.load(fresh.folder / f"{stem}.npy"))


def test_prior_output_folder_is_a_file(tmp_path, scene):
    target = tmp_path / "scene"
    shutil.copytree(scene, target, ignore=shutil.ignore_patterns("priors", "masks", "renders", "depth_prior"))
    (target / "priors").write_text("not a folder")
    with pytest.raises(DataError, match=r"priors/pydnet: prior folder is below a file"):
        run_prior(target, PyDNetBackend(threads=1))


# --- masks ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("taus", [(0.0,), (1.5,), (-1.0,), (float("nan"),), ()])
def test_validate_mask_taus(tmp_path, taus):
    with pytest.raises(DataError, match=r"--taus: "):
        validate_masks(tmp_path, "no-such-mask", taus=taus)  # refused before the mask record is even read


def test_validate_mask_taus_on_the_cli(tmp_path, capsys):
    code, text = cli(["validate-mask", "--data", tmp_path, "--mask", "m", "--taus", 0.1, 1.5], capsys)
    assert code == 2 and "--taus: 1.5 is not a threshold in (0, 1]" in text
    with pytest.raises(DataError, match=r"--tau: 0 is not a threshold"):
        check_taus((0,), "--tau")


# --- checkpoints ---------------------------------------------------------------------------------------------------


@pytest.fixture()
def checkpoint(tmp_path):
    """A real torch checkpoint with what nerfstudio's hold: tensors, nested dicts, numpy float64 scalars."""
    path = tmp_path / "step-000000009.ckpt"
    torch.save({"step": 9, "pipeline": {"w": torch.randn(64, 8)}, "lr": np.float64(1e-3)}, path)
    return path


def test_check_checkpoint(tmp_path, checkpoint):
    check_checkpoint(checkpoint)  # a complete one passes
    data = checkpoint.read_bytes()
    cases = {
        "missing.ckpt": None,
        "empty.ckpt": b"",
        "truncated.ckpt": data[: len(data) - 100],
        "random.ckpt": np.random.default_rng(0).bytes(4096),
    }
    torn = bytearray(data)
    start = data.index(b"w") + 300  # inside a stored tensor's bytes
    torn[start : start + 64] = bytes(64)
    cases["torn.ckpt"] = bytes(torn)
    for name, content in cases.items():
        if content is not None:
            (tmp_path / name).write_bytes(content)
    expect = {
        "missing.ckpt": "checkpoint not found",
        "empty.ckpt": "torn or truncated checkpoint",
        "truncated.ckpt": "torn or truncated checkpoint",
        "random.ckpt": "not a checkpoint",
        "torn.ckpt": "torn or truncated checkpoint",
    }
    for name, message in expect.items():
        with pytest.raises(DataError, match=rf"{name}: {message}") as err:
            check_checkpoint(tmp_path / name)
        assert "weights_only=False" not in str(err.value)  # never torch's advice to load unsafely
    with zipfile.ZipFile(tmp_path / "foreign.ckpt", "w") as z:
        z.writestr("notes.txt", "hello")
    with pytest.raises(DataError, match="foreign.ckpt: not a checkpoint"):
        check_checkpoint(tmp_path / "foreign.ckpt")


@pytest.fixture()
def run_config(scene, tmp_path):
    """A saved splatfacto-masked run config on the bundled scene, with an empty checkpoint folder."""
    from reliable_depth.method_configs import splatfacto_masked_config

    config = splatfacto_masked_config(10)
    config.output_dir = tmp_path / "outputs"
    config.pipeline.datamanager.data = scene
    config.set_timestamp()
    config.save_config()
    (config.get_checkpoint_dir()).mkdir(parents=True)
    return config.get_base_dir() / "config.yml", config.get_checkpoint_dir()


def test_build_mask_with_a_bad_checkpoint(scene, run_config, checkpoint, capsys):
    config_path, ckpt_dir = run_config
    with pytest.raises(DataError, match=r"nerfstudio_models: no checkpoint \(step-\*.ckpt\)"):
        build_mask(config_path, 0.18, "bad-ckpt")
    data = checkpoint.read_bytes()
    (ckpt_dir / "step-000000009.ckpt").write_bytes(data[: len(data) // 2])
    code, text = cli(["build-mask", "--load-config", config_path, "--name", "bad-ckpt"], capsys)
    assert code == 2 and "step-000000009.ckpt: torn or truncated checkpoint" in text and "Traceback" not in text
    (ckpt_dir / "step-000000009.ckpt").write_bytes(os.urandom(2048))
    with pytest.raises(DataError, match="step-000000009.ckpt: not a checkpoint"):
        build_mask(config_path, 0.18, "bad-ckpt")
    assert not (scene / "masks" / "bad-ckpt").exists()  # refused before the slow setup and any output


# --- output folders ------------------------------------------------------------------------------------------------


def test_output_folders(tmp_path, kitti_copy):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(DataError, match=r"file: scene folder is a file"):
        prepare_kitti(kitti_copy, SEQ, a_file, SPLIT)
    with pytest.raises(DataError, match=r"file/scene: scene folder is below a file"):
        prepare_kitti(kitti_copy, SEQ, a_file / "scene", SPLIT)
    assert a_file.read_text() == "x"
    ensure_writable_dir(tmp_path / "new" / "deep", "x")  # created
    assert (tmp_path / "new" / "deep").is_dir() and not list((tmp_path / "new" / "deep").iterdir())


def test_read_only_output(tmp_path):
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o555)
        target = folder / "scene"
    else:  # permission bits do not stop root; a read-only mount does (sysfs in a container)
        folder, target = None, Path("/sys/fs/reliable-depth-probe")
    try:
        with pytest.raises(DataError, match=rf"{target}: scene folder is not writable"):
            ensure_writable_dir(target, "scene folder")
    finally:
        if folder is not None:
            folder.chmod(0o755)
    assert not target.exists()


def test_align_into_a_file(tmp_path):
    scene = synthetic_scene(tmp_path)
    (scene / "depth_prior").write_text("x")
    with pytest.raises(DataError, match="depth_prior: aligned prior folder is a file"):
        align_scene(scene)
    assert (scene / "depth_prior").read_text() == "x"


# --- records -------------------------------------------------------------------------------------------------------


def test_write_json_refuses_nan(tmp_path):
    path = tmp_path / "r.json"
    with pytest.raises(DataError, match=r"r.json: refusing to write nan at frames\.000003\.mae"):
        write_json(path, {"frames": {"000003": {"mae": float("nan")}}})
    with pytest.raises(DataError, match=r"r.json: refusing to write inf at rows\[1\]"):
        write_json(path, {"rows": [1.0, np.float32(np.inf)]})
    assert not path.exists() and not list(tmp_path.iterdir())
    write_json(path, {"n/a": json_number(float("nan")), "x": json_number(np.float64(2.5))})
    assert json.loads(path.read_text()) == {"n/a": None, "x": 2.5}


# --- issue 21, point 10: one line and exit 2 where a traceback used to be --------------------------------------------


def _ns_train(scene, out, *flags):
    """ns-train splatfacto-masked for 2 CPU iterations on `scene` (a subprocess: nerfstudio's own command)."""
    import subprocess

    cmd = [str(Path(sys.executable).parent / "ns-train"), "splatfacto-masked", "--machine.device-type", "cpu"]
    cmd += ["--vis", "tensorboard", "--max-num-iterations", "2", "--output-dir", str(out), *flags]
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1")
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.parametrize("case", ["negative depth-lambda", "wrong-size mask", "wrong-size depth"])
def test_ns_train_refuses_in_one_line(scene, tmp_path, case):
    """Failed on main: ns-train trained with depth-lambda -1, and a wrong-size mask or depth map was a traceback."""
    work = tmp_path / "scene"
    shutil.copytree(scene, work)
    stem = Path(json.loads((work / "transforms.json").read_text())["train_filenames"][0]).stem
    data = ["reliable-depth-data", "--data", str(work), "--depth-dir", "lidar_depth"]
    flags, names = ["--pipeline.model.depth-lambda", "0.1"], stem
    if case == "negative depth-lambda":
        flags, names = ["--pipeline.model.depth-lambda", "-1"], "--pipeline.model.depth-lambda"
    elif case == "wrong-size mask":
        (work / "masks" / "m").mkdir(parents=True)
        for f in json.loads((work / "transforms.json").read_text())["train_filenames"]:
            write_image(work / "masks" / "m" / f"{Path(f).stem}.png", np.full((7, 9), 255, np.uint8))
        data += ["--mask-name", "m"]
    else:
        np.save(work / "lidar_depth" / f"{stem}.npy", np.ones((7, 9), np.float32))
    proc = _ns_train(work, tmp_path / "out", *flags, *data)
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in proc.stderr, proc.stderr[-3000:]


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda frames: frames.append(dict(frames[0])), r"frames\[\d+\] lists images/\S+ again \(as frames\[0\]\)"),
        (lambda frames: frames[1].pop("file_path"), r"frames\[1\] has no file_path"),
    ],
)
def test_transforms_frames_are_checked(scene, tmp_path, edit, match):
    """Failed on main: a frame listed twice was accepted silently, a frame without file_path was a KeyError."""
    from reliable_depth.data.dataparser import ReliableDepthDataParserConfig
    from reliable_depth.data.scene import Scene

    work = tmp_path / "scene"
    shutil.copytree(scene, work)
    meta = json.loads((work / "transforms.json").read_text())
    edit(meta["frames"])
    (work / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=match):
        Scene.at(work)
    with pytest.raises(DataError, match=match):
        ReliableDepthDataParserConfig(data=work).setup().get_dataparser_outputs("train")


def test_a_full_disk_is_one_line(scene, tmp_path, monkeypatch):
    """Failed on main: a checkpoint save on a full disk ended in torch's "unexpected pos" traceback, a JSON record in
    an OSError."""
    import errno

    from reliable_depth import io
    from reliable_depth.protocol.config import TrainConfig
    from reliable_depth.protocol.training import train, trainer_config

    def full(*args, **kwargs):
        raise RuntimeError(
            "[enforce fail at inline_container.cc:783] . PytorchStreamWriter failed writing file "
            "data/0: file write failed ... unexpected pos 64 vs 0"
        )

    monkeypatch.setattr(torch, "save", full)
    config = trainer_config(
        TrainConfig(iters=2, save_every=1, device="cpu", random_points=3000), scene, tmp_path / "m", "cpu"
    )
    with pytest.raises(DataError, match=r"step-\d+.ckpt: could not write the checkpoint \(\d+ bytes free\)"):
        train(config, "k", log=lambda *_: None)

    def no_space(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io.os, "replace", no_space)
    with pytest.raises(DataError, match=r"r.json: could not be written, no space left \(No space left on device\)"):
        write_json(tmp_path / "r.json", {"a": 1})


@pytest.mark.parametrize("manifest", [[1, 2], {"stages": {"prior": [1]}}, {"stages": []}])
def test_a_manifest_of_the_wrong_structure(scene, tmp_path, manifest):
    """Failed on main: an AttributeError / TypeError from the manifest's reader."""
    from reliable_depth.protocol.config import PipelineConfig, TrainConfig
    from reliable_depth.protocol.run import run_pipeline

    (tmp_path / "run" / "rgb").mkdir(parents=True)
    (tmp_path / "run" / "rgb" / "manifest.json").write_text(json.dumps(manifest))
    cfg = PipelineConfig(data=scene, output=tmp_path / "run", train=TrainConfig(iters=2, device="cpu"))
    with pytest.raises(DataError, match=r"rgb/manifest.json: "):
        run_pipeline(cfg, log=lambda *_: None)


def test_ctrl_c_and_a_failed_sweep_end_in_one_line(tmp_path, capsys, monkeypatch):
    """Failed on main: Ctrl-C and the end of a failed sweep printed tracebacks."""
    from reliable_depth import cli as cli_module
    from reliable_depth.sweep import JobFailures

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_module.Report, "main", interrupted)
    code, text = cli(["report", "--runs", tmp_path, "--output", tmp_path / "r"], capsys)
    assert code == 130 and text.strip().splitlines() == [
        "interrupted; finished stages and checkpoints are kept: rerun the same command to resume"
    ]

    def failed(self):
        raise JobFailures("1 job(s) failed:\n  sfnd/splatfacto-masked/lidar/seed0/rgb: RuntimeError: boom")

    monkeypatch.setattr(cli_module.Sweep, "main", failed)
    code, text = cli(["sweep", "--config", tmp_path / "s.yaml"], capsys)
    assert code == 1 and "Traceback" not in text and text.startswith("error: 1 job(s) failed:")
