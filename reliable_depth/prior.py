"""Step 1a of the method: relative depth from a monocular network for every image of a scene.

Backends share one small interface (`PriorBackend.predict`: RGB uint8 images -> float32 maps at image resolution)
and say whether their output grows with disparity ("disparity") or with depth ("depth"); alignment uses that to
pick its space. Raw maps go to SCENE/priors/NAME/<stem>.npy with prior.json recording the network's identity
(backend, model, checkpoint path and content id, input size, sense) and the sha1 of each image a map came from.
The run is resumable: a finished map is skipped while its network and its image are unchanged.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from reliable_depth.data.scene import PRIORS_DIR
from reliable_depth.io import DataError, ensure_writable_dir, read_image, read_json, sha1_file, write_json, write_npy

Sense = Literal["disparity", "depth"]
ASSETS = Path(__file__).resolve().parent / "assets"
PYDNET_KITTI = ASSETS / "models" / "pydnet_kitti" / "mobile_pydnet_pruned35.tflite"


IDENTITY_KEYS = ("backend", "model", "checkpoint", "checkpoint_id", "input_size", "sense")
"""What makes two prior runs the same network: a map is reused only when these match and its image is unchanged."""


def checkpoint_identity(path: Path, hash_limit: int = 64 << 20) -> str:
    """Content identity of a weights file or folder: sha1 of each file's bytes up to `hash_limit` bytes (the
    shipped PyDNet is 2 MB), size and modification time above it (hashing a 1.3 GB DA-V2-Large on every run would
    cost seconds); a folder combines its files' names and identities."""
    path = Path(path)
    files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
    digest = hashlib.sha1()
    for f in files:
        st = f.stat()
        part = sha1_file(f) if st.st_size <= hash_limit else f"size={st.st_size}:mtime_ns={st.st_mtime_ns}"
        digest.update(f"{f.relative_to(path) if path.is_dir() else f.name}:{part}\n".encode())
    return digest.hexdigest()


class PriorBackend:
    """A monocular network. Subclasses set `name`, `model_name`, `sense`, `checkpoint`, `checkpoint_id` and `input_size`
    and implement `predict`."""

    name: str = ""
    model_name: str = ""
    sense: Sense = "disparity"
    checkpoint: str = ""
    checkpoint_id: str = ""
    input_size: Sequence[int] = ()
    batch_size: int = 1

    def predict(self, images: List[np.ndarray]) -> List[np.ndarray]:
        """Relative maps (float32, H x W of each input) for a batch of RGB uint8 images."""
        raise NotImplementedError

    def frame_key(self, image: Path) -> str:
        """What one map depends on besides the network: the sha1 of its image file."""
        return sha1_file(image)

    def record(self) -> Dict:
        return {
            "backend": self.name,
            "model": self.model_name,
            "checkpoint": self.checkpoint,
            "checkpoint_id": self.checkpoint_id,
            "input_size": list(self.input_size),
            "sense": self.sense,
        }


class PyDNetBackend(PriorBackend):
    """PyDNet TFLite networks on the CPU through ai-edge-litert.

    Two files are known by their input layout (see docs/priors.md for how input scaling and output sense were
    established against LiDAR on the bundled frames):
    - mobile PyDNet (KITTI, MIT; shipped): NCHW [1, 3, 192, 640], RGB in [0, 1]. Its raw output is *negated*
      disparity (it falls as 1/d rises), so the backend returns its negative: sense "disparity".
    - PyDNet++ "in the wild" (research-only weights, never shipped): NHWC [1, 448, 640, 3], RGB in [0, 1], first
      output at full network resolution. Its output rises with depth and fits best in depth space: sense "depth".
    """

    name = "pydnet"

    def __init__(self, checkpoint: Optional[Path] = None, threads: Optional[int] = None) -> None:
        path = Path(checkpoint) if checkpoint is not None else PYDNET_KITTI
        if not path.is_file():
            raise DataError(f"{path}: PyDNet TFLite file not found")
        from ai_edge_litert.interpreter import Interpreter

        self.interpreter = Interpreter(model_path=str(path), num_threads=threads or os.cpu_count())
        self.interpreter.allocate_tensors()
        self.input = self.interpreter.get_input_details()[0]
        self.output = self.interpreter.get_output_details()[0]
        shape = tuple(int(v) for v in self.input["shape"])
        if len(shape) == 4 and shape[1] == 3:
            self.layout, self.negate, self.sense = "nchw", True, "disparity"
            self.input_size = (shape[2], shape[3])
        elif len(shape) == 4 and shape[3] == 3:
            self.layout, self.negate, self.sense = "nhwc", False, "depth"
            self.input_size = (shape[1], shape[2])
        else:
            raise DataError(f"{path}: unexpected PyDNet input shape {shape}")
        self.checkpoint = str(path)
        self.model_name = path.stem
        self.checkpoint_id = checkpoint_identity(path)

    def raw_output(self, image: np.ndarray) -> np.ndarray:
        """The network's map at its own output resolution, with the sense normalised (see the class doc)."""
        h_in, w_in = self.input_size
        x = cv2.resize(image, (w_in, h_in), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        x = x.transpose(2, 0, 1)[None] if self.layout == "nchw" else x[None]
        self.interpreter.set_tensor(self.input["index"], np.ascontiguousarray(x))
        self.interpreter.invoke()
        out = np.squeeze(self.interpreter.get_tensor(self.output["index"])).astype(np.float32)
        return -out if self.negate else out

    @staticmethod
    def upsample(raw: np.ndarray, height: int, width: int) -> np.ndarray:
        return cv2.resize(raw, (width, height), interpolation=cv2.INTER_LINEAR)

    def predict(self, images: List[np.ndarray]) -> List[np.ndarray]:
        return [self.upsample(self.raw_output(im), *im.shape[:2]) for im in images]


DA_V2_MODELS = {
    "small": "depth-anything/Depth-Anything-V2-Small-hf",
    "base": "depth-anything/Depth-Anything-V2-Base-hf",
    "large": "depth-anything/Depth-Anything-V2-Large-hf",
    "metric-outdoor-small": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf",
    "metric-outdoor-base": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Base-hf",
    "metric-outdoor-large": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Large-hf",
}


def resolve_device(device: Optional[str]) -> str:
    """The torch device a backend runs on: `device` as given, or cuda when one is visible else cpu (None, "auto")."""
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise DataError(f"--device {device!r}: not a torch device ({err})") from err
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise DataError(f"--device {device}: no CUDA device is visible")
    return str(device)


def resolve_hf_checkpoint(checkpoint: Optional[Path], model: str) -> Path:
    """A local Depth Anything checkpoint folder: `checkpoint`, or the model's snapshot in the local HF cache.

    Never downloads. Without weights, stops with where to put them.
    """
    repo = DA_V2_MODELS.get(model, model)
    if checkpoint is not None:
        checkpoint = Path(checkpoint)
        if not (checkpoint / "config.json").is_file():
            raise DataError(f"{checkpoint}: not a Hugging Face checkpoint folder (no config.json)")
        return checkpoint
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo, local_files_only=True))
    except Exception as err:  # LocalEntryNotFoundError and friends: nothing cached
        from huggingface_hub.constants import HF_HUB_CACHE

        raise DataError(
            f"Depth Anything V2 weights for {repo!r} are not available locally. On a machine with internet run "
            f"`huggingface-cli download {repo} --local-dir DIR`, copy DIR here and pass --checkpoint DIR, or place "
            f"the snapshot in the Hugging Face cache ({HF_HUB_CACHE})."
        ) from err


class DepthAnythingV2Backend(PriorBackend):
    """Depth Anything V2 (relative or metric) through Hugging Face transformers, from local files only.

    Relative models output affine-invariant disparity; metric models output metres (sense "depth").
    """

    name = "depth-anything-v2"

    def __init__(
        self,
        checkpoint: Optional[Path] = None,
        model: str = "small",
        batch_size: int = 4,
        device: Optional[str] = None,
    ) -> None:
        import torch
        from transformers import AutoImageProcessor, AutoModelForDepthEstimation

        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise DataError(f"--batch-size must be an integer >= 1, got {batch_size!r}")
        device = resolve_device(device)
        path = resolve_hf_checkpoint(checkpoint, model)
        self.processor = AutoImageProcessor.from_pretrained(path, local_files_only=True)
        self.model = AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True).to(device).eval()
        self.torch, self.device = torch, device
        config = self.model.config
        self.sense = "depth" if getattr(config, "depth_estimation_type", "relative") == "metric" else "disparity"
        size = getattr(self.processor, "size", None) or {}
        self.input_size = (size.get("height", 0), size.get("width", 0))
        self.checkpoint = str(path)
        self.model_name = DA_V2_MODELS.get(model, model) if checkpoint is None else Path(path).name
        self.checkpoint_id = checkpoint_identity(path)
        self.batch_size = batch_size

    def predict(self, images: List[np.ndarray]) -> List[np.ndarray]:
        from PIL import Image

        inputs = self.processor(images=[Image.fromarray(im) for im in images], return_tensors="pt").to(self.device)
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        sizes = [im.shape[:2] for im in images]
        post = self.processor.post_process_depth_estimation(outputs, target_sizes=sizes)
        return [p["predicted_depth"].float().cpu().numpy() for p in post]


class PrecomputedBackend(PriorBackend):
    """Maps made by any other tool: DIR/<image stem>.npy (float) or .png (16-bit), one per image."""

    name = "precomputed"

    def __init__(self, maps: Path, sense: Sense) -> None:
        self.maps = Path(maps)
        if not self.maps.is_dir():
            raise DataError(f"{self.maps}: folder of precomputed maps not found")
        if sense not in ("disparity", "depth"):
            raise DataError(f"--sense must be disparity or depth, got {sense!r}")
        self.sense = sense
        self.checkpoint = str(self.maps)
        self.input_size = ()

    def source(self, stem: str) -> Path:
        npy, png = self.maps / f"{stem}.npy", self.maps / f"{stem}.png"
        if npy.exists():
            return npy
        if png.exists():
            return png
        raise DataError(f"{self.maps}: no map for image {stem} ({stem}.npy or {stem}.png)")

    def frame_key(self, image: Path) -> str:
        """The image's sha1 and the source map's: a replaced map file is recomputed too."""
        return f"{sha1_file(image)}+{sha1_file(self.source(image.stem))}"

    def load(self, stem: str, height: int, width: int) -> np.ndarray:
        npy, png = self.maps / f"{stem}.npy", self.maps / f"{stem}.png"
        if npy.exists():
            data = np.load(npy)
            if not np.issubdtype(data.dtype, np.floating):
                raise DataError(f"{npy}: expected a float map, got {data.dtype}")
        elif png.exists():
            data = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            if data is None or data.dtype != np.uint16 or data.ndim != 2:
                raise DataError(f"{png}: expected a single-channel 16-bit PNG")
        else:
            raise DataError(f"{self.maps}: no map for image {stem} ({stem}.npy or {stem}.png)")
        data = np.squeeze(data).astype(np.float32)
        if data.shape != (height, width):
            raise DataError(f"{npy if npy.exists() else png}: map is {data.shape[::-1]}, image is {(width, height)}")
        if not np.isfinite(data).all():
            raise DataError(f"{npy if npy.exists() else png}: map contains NaN or inf")
        return data


def scene_images(scene: Path) -> List[Path]:
    """Every image of a nerfstudio scene (train and test), in transforms.json order."""
    meta = read_json(Path(scene) / "transforms.json")
    return [Path(scene) / f["file_path"] for f in meta["frames"]]


@dataclass
class PriorRun:
    """What `run_prior` did."""

    folder: Path
    computed: List[str] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)


def image_inputs(scene: Path, backend: Optional[PriorBackend] = None) -> Dict[str, str]:
    """Per image stem, the key its map depends on (the image file's sha1; `backend.frame_key` when given)."""
    keys = {}
    for path in scene_images(scene):
        if not path.is_file():
            raise DataError(f"{path}: image not found (listed in {Path(scene) / 'transforms.json'})")
        keys[path.stem] = backend.frame_key(path) if backend is not None else sha1_file(path)
    return keys


def run_prior(scene: Path, backend: PriorBackend, name: Optional[str] = None, overwrite: bool = False) -> PriorRun:
    """Run `backend` over every image of `scene`; maps to SCENE/priors/NAME/<stem>.npy, record to prior.json.

    A map is reused only when prior.json says it came from this network (IDENTITY_KEYS) and from the same image
    content (its sha1, recorded per stem under "inputs"); maps of changed images are recomputed. Another network
    under the same name is refused unless `overwrite`.
    """
    scene = Path(scene)
    folder = scene / PRIORS_DIR / (name or backend.name)
    record_path = folder / "prior.json"
    record = backend.record()
    done: Dict[str, str] = {}
    if record_path.exists() and not overwrite:
        old = read_json(record_path)
        if {k: old.get(k) for k in IDENTITY_KEYS} != {k: record[k] for k in IDENTITY_KEYS}:
            changed = [k for k in IDENTITY_KEYS if old.get(k) != record[k]]
            raise DataError(
                f"{record_path}: these maps came from {old.get('backend')} ({old.get('checkpoint')}), not this "
                f"{backend.name} ({backend.checkpoint}; differs in {', '.join(changed)}); pass --overwrite to "
                "replace them or --name to keep both"
            )
        done = old.get("inputs") or {}
    inputs = image_inputs(scene, backend)
    ensure_writable_dir(folder, "prior folder")
    images = scene_images(scene)
    run = PriorRun(folder)
    todo = []
    for path in images:
        if (folder / f"{path.stem}.npy").exists() and done.get(path.stem) == inputs[path.stem]:
            run.skipped.append(path.stem)
        else:
            todo.append(path)
    finished = {s: inputs[s] for s in run.skipped}

    def save(status: str) -> None:
        write_json(record_path, {**record, "status": status, "frames": list(finished), "inputs": finished})

    save("running")
    progress = tqdm(total=len(todo), desc=f"prior {backend.name}", unit="img")
    for start in range(0, len(todo), max(1, backend.batch_size)):
        batch = todo[start : start + max(1, backend.batch_size)]
        rgbs = [read_image(p) for p in batch]
        if isinstance(backend, PrecomputedBackend):
            maps = [backend.load(p.stem, *im.shape[:2]) for p, im in zip(batch, rgbs)]
        else:
            maps = backend.predict(rgbs)
        for path, image, depth_map in zip(batch, rgbs, maps):
            if depth_map.shape != image.shape[:2]:
                raise DataError(
                    f"{path}: {backend.name} returned a {depth_map.shape} map for a {image.shape[:2]} image"
                )
            write_npy(folder / f"{path.stem}.npy", depth_map.astype(np.float32))
            run.computed.append(path.stem)
            finished[path.stem] = inputs[path.stem]
        save("running")  # a resumed run keeps what this batch finished
        progress.update(len(batch))
    progress.close()
    finished = {p.stem: inputs[p.stem] for p in images}  # scene order
    save("complete")
    return run


def load_prior_record(folder: Path) -> Dict:
    record = read_json(Path(folder) / "prior.json")
    if record.get("status") != "complete":
        raise DataError(f"{folder / 'prior.json'}: prior run did not finish; rerun `reliable-depth prior` to resume")
    return record


def prior_key(scene: Path, name: str) -> str:
    """Content key of a finished prior run: a hash of its network identity and of the image content its maps came
    from. DataError when the run is unfinished, predates image keys, or any image changed since (stale maps)."""
    scene = Path(scene)
    folder = scene / PRIORS_DIR / name
    record = load_prior_record(folder)
    recorded = record.get("inputs")
    if not isinstance(recorded, dict):
        raise DataError(
            f"{folder / 'prior.json'}: records no image hashes (an older or hand-made record); "
            "rerun `reliable-depth prior --overwrite`"
        )
    for stem, sha in image_inputs(scene).items():
        if str(recorded.get(stem, "")).split("+")[0] != sha:
            raise DataError(
                f"{folder / (stem + '.npy')}: stale map, its image {stem} changed since the prior ran (or was never "
                "predicted); rerun `reliable-depth prior`"
            )
    identity = {k: record.get(k) for k in IDENTITY_KEYS}
    blob = json.dumps({"identity": identity, "inputs": recorded}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()


def network_identity(
    backend: str, checkpoint: Optional[Path] = None, model: str = "small", maps: Optional[Path] = None
) -> Dict:
    """The identity fields a backend would record (backend, model, checkpoint, checkpoint_id), without building
    the network: what a resuming caller compares with prior.json before paying for a model load."""
    if backend == "pydnet":
        path = Path(checkpoint) if checkpoint is not None else PYDNET_KITTI
        if not path.is_file():
            raise DataError(f"{path}: PyDNet TFLite file not found")
        return {
            "backend": "pydnet",
            "model": path.stem,
            "checkpoint": str(path),
            "checkpoint_id": checkpoint_identity(path),
        }
    if backend == "depth-anything-v2":
        path = resolve_hf_checkpoint(checkpoint, model)
        name = DA_V2_MODELS.get(model, model) if checkpoint is None else Path(path).name
        return {"backend": backend, "model": name, "checkpoint": str(path), "checkpoint_id": checkpoint_identity(path)}
    if backend == "precomputed":
        if maps is None:
            raise DataError("--backend precomputed needs --maps DIR")
        return {"backend": backend, "model": "", "checkpoint": str(Path(maps)), "checkpoint_id": ""}
    raise DataError(f"--backend must be pydnet, depth-anything-v2 or precomputed, got {backend!r}")


def same_network(scene: Path, name: str, identity: Dict) -> bool:
    """SCENE/priors/NAME/prior.json names the network `identity` (from `network_identity`): its maps of unchanged
    images can be kept."""
    path = Path(scene) / PRIORS_DIR / name / "prior.json"
    try:
        record = read_json(path)
    except DataError:
        return False
    return isinstance(record, dict) and all(record.get(k) == v for k, v in identity.items())


def reusable_prior_key(scene: Path, name: str, identity: Dict) -> Optional[str]:
    """`prior_key` of SCENE/priors/NAME when it is a finished run of the network `identity` (from
    `network_identity`) over the scene's current images (and, for precomputed maps, the current source files);
    None when it must be (re)computed."""
    try:
        key = prior_key(scene, name)
    except DataError:
        return None
    record = read_json(Path(scene) / PRIORS_DIR / name / "prior.json")
    if any(record.get(k) != v for k, v in identity.items()):
        return None
    if identity.get("backend") == "precomputed":
        try:
            current = image_inputs(scene, PrecomputedBackend(Path(identity["checkpoint"]), record["sense"]))
        except DataError:
            return None
        if current != record.get("inputs"):
            return None
    return key
