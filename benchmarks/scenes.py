"""Pack what benchmarks/device.sh needs on the GPU machine into .gpu/ (an ignored folder carried by the device call).

The GPU machine has no nerfstudio, gsplat or TFLite runtime and each call carries at most 64 MiB, so:
- the cp312 wheels and the prebuilt gsplat kernel from ../shared/device (without lxml, which training never
  imports; rawpy is imported by nerfstudio's dataparser configs and stays);
- the full-resolution scene of ../shared/data/kitti_odom_sfnd under the paper's sparse split (every 2nd frame, 15
  frames, 3 test) with its LiDAR depth stored sparsely;
- PyDNet-KITTI's raw output at network resolution, computed here on the CPU (TFLite is a CPU runtime); the bench
  upsamples it exactly as the pydnet backend does.
    python -m benchmarks pack --shared ../shared
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
from reliable_depth.data.kitti import SplitSpec, prepare_kitti
from reliable_depth.io import read_image
from reliable_depth.prior import PyDNetBackend, scene_images

SKIP_WHEELS = ("lxml-",)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--shared", type=Path, default=Path("../shared"))
    parser.add_argument("--out", type=Path, default=Path(".gpu"))
    parser.add_argument("--downscale", type=int, default=1, help="smaller scene, for a --smoke run on the CPU")
    args = parser.parse_args()
    out = args.out
    shutil.rmtree(out, ignore_errors=True)
    (out / "wheels").mkdir(parents=True)
    for whl in sorted((args.shared / "device" / "wheels-cp312").glob("*.whl")):
        if not whl.name.startswith(SKIP_WHEELS):
            shutil.copy(whl, out / "wheels" / whl.name)
    shutil.copy(next((args.shared / "device").glob("gsplat_cuda-*.so")), out / "gsplat_cuda.so")
    pack_scene(args.shared / "data" / "kitti_odom_sfnd", "2011_09_26_sfnd", out / "scene", args.downscale)
    pack_half_prior(out)
    total = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"{out}: {total / 2**20:.1f} MiB")


def pack_scene(kitti_root: Path, sequence: str, scene: Path, downscale: int = 1, max_points: int = 150_000) -> Path:
    """The paper's sparse split of a KITTI fragment with its LiDAR depth stored sparsely and PyDNet-KITTI's raw output
    at network resolution (`unpack_scene` rebuilds the scene from it)."""
    prepare_kitti(
        kitti_root,
        sequence,
        scene,
        SplitSpec(subsample=2, test_every=5),
        downscale,
        max_points=max_points // downscale**2,
    )
    stems, rows, cols, vals, counts = [], [], [], [], []
    for npy in sorted((scene / "lidar_depth").glob("*.npy")):
        d = np.load(npy)
        r, c = np.nonzero(d)
        stems.append(npy.stem)
        rows.append(r.astype(np.uint16))
        cols.append(c.astype(np.uint16))
        vals.append(d[r, c])
        counts.append(len(r))
    np.savez_compressed(
        scene / "lidar_sparse.npz",
        stems=np.array(stems),
        shape=np.array(d.shape),
        counts=np.array(counts),
        rows=np.concatenate(rows),
        cols=np.concatenate(cols),
        vals=np.concatenate(vals),
    )
    shutil.rmtree(scene / "lidar_depth")
    backend = PyDNetBackend()
    raw, times = {}, []
    for path in scene_images(scene):
        image = read_image(path)
        t = time.perf_counter()
        raw[path.stem] = backend.raw_output(image)
        times.append(time.perf_counter() - t)
    np.savez_compressed(
        scene / "pydnet_raw.npz", seconds_per_frame=np.median(times), record=json.dumps(backend.record()), **raw
    )
    return scene


def unpack_scene(packed: Path, work: Path) -> Path:
    """The inverse of main(), on the GPU machine: lidar_depth/*.npy and priors/pydnet/*.npy rebuilt from the pack."""
    from reliable_depth.io import write_npy

    scene = work / "scene"
    if scene.exists():
        shutil.rmtree(scene)
    shutil.copytree(packed, scene)
    lid = np.load(scene / "lidar_sparse.npz")
    shape = tuple(int(x) for x in lid["shape"])
    offsets = np.concatenate([[0], np.cumsum(lid["counts"])])
    for i, stem in enumerate(lid["stems"]):
        d = np.zeros(shape, np.float32)
        sl = slice(offsets[i], offsets[i + 1])
        d[lid["rows"][sl], lid["cols"][sl]] = lid["vals"][sl]
        write_npy(scene / "lidar_depth" / f"{stem}.npy", d)
    write_prior_from_raw(scene, scene / "pydnet_raw.npz", shape)
    return scene


def write_prior_from_raw(scene: Path, raw_npz: Path, shape) -> None:
    """SCENE/priors/pydnet/ from PyDNet's raw outputs computed on the CPU machine (TFLite is a CPU runtime), upsampled
    as the pydnet backend does, with a prior.json keyed on this machine's weights path and the scene's images."""
    from reliable_depth.io import write_json, write_npy
    from reliable_depth.prior import image_inputs, network_identity

    raw = np.load(raw_npz)
    record = json.loads(str(raw["record"]))
    stems = []
    for key in raw.files:
        if key in ("seconds_per_frame", "record"):
            continue
        write_npy(scene / "priors" / "pydnet" / f"{key}.npy", PyDNetBackend.upsample(raw[key], *shape))
        stems.append(key)
    record = {**record, **network_identity("pydnet")}  # the content hash matches; the path is this machine's
    write_json(
        scene / "priors" / "pydnet" / "prior.json",
        {
            **record,
            "status": "complete",
            "frames": stems,
            "inputs": image_inputs(scene),
            "note": "raw output computed on the CPU machine",
        },
    )


HALF_SPLIT = SplitSpec(subsample=2, test_every=5)


def pack_half_prior(out: Path) -> None:
    """PyDNet's raw output for the bundled half-resolution frames (reliable_depth/assets, 621x187) under the paper's
    split: on the GPU machine `prepare_half_scene` rebuilds that scene from the checkout and adds this prior."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "half"
        prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, HALF_SPLIT, downscale=1, max_points=60_000)
        backend = PyDNetBackend()
        raw = {path.stem: backend.raw_output(read_image(path)) for path in scene_images(scene)}
        np.savez_compressed(
            out / "pydnet_raw_half.npz", seconds_per_frame=0.0, record=json.dumps(backend.record()), **raw
        )


def prepare_half_scene(packed_root: Path, work: Path) -> Path:
    """The bundled frames at 621x187 (paper split, 60k LiDAR seeds) with the packed PyDNet prior."""
    scene = work / "scene_half"
    if scene.exists():
        shutil.rmtree(scene)
    meta = prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, HALF_SPLIT, downscale=1, max_points=60_000)
    write_prior_from_raw(scene, Path(packed_root) / "pydnet_raw_half.npz", (meta["h"], meta["w"]))
    return scene


if __name__ == "__main__":
    main()
