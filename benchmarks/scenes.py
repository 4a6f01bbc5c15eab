"""Pack what benchmarks/device.sh needs on the GPU machine into .gpu/ (an ignored folder carried by the device call).

The GPU machine has no nerfstudio, gsplat or TFLite runtime and each call carries at most 64 MiB, so:
- the cp312 wheels and the prebuilt gsplat kernel from ../shared/device (without lxml, which training never
  imports; rawpy is imported by nerfstudio's dataparser configs and stays);
- the full-resolution scene of ../shared/data/kitti_odom_sfnd under the paper's sparse split (every 2nd frame, 15
  frames, 3 test) with its LiDAR depth stored sparsely;
- PyDNet-KITTI's raw output at network resolution, computed here on the CPU (TFLite is a CPU runtime); the bench
  upsamples it exactly as the pydnet backend does;
- for the bundled 621x187 scene (the study's `resolution: half`): PyDNet-KITTI's raw output, and the maps of PyDNet++
  "wild" (SHARED/models/pydnet_wild, research-only weights: only its outputs travel, never the weights) at image size,
  as `reliable-depth prior --checkpoint` writes them; on the GPU machine `prepare_half_scene` writes both as
  SCENE/priors/pydnet and SCENE/priors/pydnet_wild (the latter read there as backend precomputed).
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
    pack_half_prior(out, args.shared / WILD)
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


def write_prior_from_raw(scene: Path, raw_npz: Path, shape, name: str = "pydnet", shipped: bool = True) -> None:
    """SCENE/priors/NAME/ from PyDNet's raw outputs computed on the CPU machine (TFLite is a CPU runtime), upsampled
    as the pydnet backend does (an image-sized map stays as it is), with a prior.json keyed on the scene's images.
    shipped: the identity is the shipped PyDNet-KITTI's on this machine (its content hash matches); otherwise the
    record made where the network ran (name, checkpoint path there, checkpoint_id), read here as precomputed maps."""
    from reliable_depth.io import write_json, write_npy
    from reliable_depth.prior import image_inputs, network_identity

    raw = np.load(raw_npz)
    record = json.loads(str(raw["record"]))
    stems = []
    for key in raw.files:
        if key in ("seconds_per_frame", "record"):
            continue
        m = raw[key].astype(np.float32)
        write_npy(
            scene / "priors" / name / f"{key}.npy", m if m.shape == tuple(shape) else PyDNetBackend.upsample(m, *shape)
        )
        stems.append(key)
    if shipped:
        record = {**record, **network_identity("pydnet")}  # the content hash matches; the path is this machine's
    write_json(
        scene / "priors" / name / "prior.json",
        {
            **record,
            "status": "complete",
            "frames": stems,
            "inputs": image_inputs(scene),
            "note": "raw output computed on the CPU machine",
        },
    )


HALF_SPLIT = SplitSpec(subsample=2, test_every=5)
WILD = Path("models/pydnet_wild/optimized_pydnet++.tflite")
"""PyDNet++ "wild" under the shared folder (research-only weights: never copied, only its outputs are packed)."""
WILD_PRIOR = "pydnet_wild"
"""SCENE/priors/ name of the wild network's maps (the study's `priors` entry of the same name)."""


def pack_half_prior(out: Path, wild: Path = None) -> None:
    """PyDNet's raw output for the bundled half-resolution frames (reliable_depth/assets, 621x187) under the paper's
    split, and the wild network's image-sized maps (float32; when `wild`
    exists): on the GPU machine `prepare_half_scene` rebuilds that scene from the checkout and adds these priors."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "half"
        prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, HALF_SPLIT, downscale=1, max_points=60_000)
        backend = PyDNetBackend()
        raw = {path.stem: backend.raw_output(read_image(path)) for path in scene_images(scene)}
        np.savez_compressed(
            out / "pydnet_raw_half.npz", seconds_per_frame=0.0, record=json.dumps(backend.record()), **raw
        )
        if wild is not None and Path(wild).is_file():
            net = PyDNetBackend(wild)
            maps = {p.stem: net.predict([read_image(p)])[0] for p in scene_images(scene)}
            np.savez_compressed(
                out / f"{WILD_PRIOR}_half.npz", seconds_per_frame=0.0, record=json.dumps(net.record()), **maps
            )
        elif wild is not None:
            print(f"{wild}: not found; the pack holds PyDNet-KITTI only")


def prepare_half_scene(packed_root: Path, work: Path) -> Path:
    """The bundled frames at 621x187 (paper split, 60k LiDAR seeds) with the packed PyDNet priors."""
    scene = work / "scene_half"
    if scene.exists():
        shutil.rmtree(scene)
    meta = prepare_kitti(BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, HALF_SPLIT, downscale=1, max_points=60_000)
    write_prior_from_raw(scene, Path(packed_root) / "pydnet_raw_half.npz", (meta["h"], meta["w"]))
    wild = Path(packed_root) / f"{WILD_PRIOR}_half.npz"
    if wild.exists():
        write_prior_from_raw(scene, wild, (meta["h"], meta["w"]), WILD_PRIOR, shipped=False)
    return scene


if __name__ == "__main__":
    main()
