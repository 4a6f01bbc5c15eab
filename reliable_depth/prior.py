"""Step 1a of the method: relative depth from a monocular network for every image of a scene.

Backends share one small interface (`PriorBackend.predict`: RGB uint8 images -> float32 maps at image resolution)
and say whether their output grows with disparity ("disparity") or with depth ("depth"); alignment uses that to
pick its space. Raw maps go to SCENE/priors/NAME/<stem>.npy with prior.json recording backend, checkpoint, input
size and sense. The run is resumable: finished frames are skipped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from reliable_depth.io import DataError, read_image, read_json, write_json, write_npy

Sense = Literal["disparity", "depth"]
ASSETS = Path(__file__).resolve().parent / "assets"
PYDNET_KITTI = ASSETS / "models" / "pydnet_kitti" / "mobile_pydnet_pruned35.tflite"
PRIORS_DIR = "priors"


class PriorBackend:
    """A monocular network. Subclasses set `name`, `sense`, `checkpoint` and `input_size` and implement `predict`."""

    name: str = ""
    sense: Sense = "disparity"
    checkpoint: str = ""
    input_size: Sequence[int] = ()
    batch_size: int = 1

    def predict(self, images: List[np.ndarray]) -> List[np.ndarray]:
        """Relative maps (float32, H x W of each input) for a batch of RGB uint8 images."""
        raise NotImplementedError

    def record(self) -> Dict:
        return {
            "backend": self.name,
            "checkpoint": self.checkpoint,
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
        self, checkpoint: Optional[Path] = None, model: str = "small", batch_size: int = 4, device: str = "cpu"
    ) -> None:
        import torch
        from transformers import AutoImageProcessor, AutoModelForDepthEstimation

        path = resolve_hf_checkpoint(checkpoint, model)
        self.processor = AutoImageProcessor.from_pretrained(path, local_files_only=True)
        self.model = AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True).to(device).eval()
        self.torch, self.device = torch, device
        self.sense = (
            "depth" if getattr(self.model.config, "depth_estimation_type", "relative") == "metric" else "disparity"
        )
        size = getattr(self.processor, "size", None) or {}
        self.input_size = (size.get("height", 0), size.get("width", 0))
        self.checkpoint = str(path)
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
        self.sense = sense
        self.checkpoint = str(self.maps)
        self.input_size = ()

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


def run_prior(scene: Path, backend: PriorBackend, name: Optional[str] = None, overwrite: bool = False) -> PriorRun:
    """Run `backend` over every image of `scene`; maps to SCENE/priors/NAME/<stem>.npy, record to prior.json."""
    scene = Path(scene)
    folder = scene / PRIORS_DIR / (name or backend.name)
    record_path = folder / "prior.json"
    record = backend.record()
    if record_path.exists() and not overwrite:
        old = read_json(record_path)
        if {k: old.get(k) for k in record} != record:
            raise DataError(
                f"{record_path}: these maps came from {old.get('backend')} ({old.get('checkpoint')}); "
                "pass --overwrite to replace them or --name to keep both"
            )
    images = scene_images(scene)
    run = PriorRun(folder)
    todo = []
    for path in images:
        if (folder / f"{path.stem}.npy").exists() and not overwrite:
            run.skipped.append(path.stem)
        else:
            todo.append(path)
    write_json(record_path, {**record, "status": "running", "frames": run.skipped})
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
        progress.update(len(batch))
    progress.close()
    write_json(record_path, {**record, "status": "complete", "frames": [p.stem for p in images]})
    return run


def load_prior_record(folder: Path) -> Dict:
    record = read_json(Path(folder) / "prior.json")
    if record.get("status") != "complete":
        raise DataError(f"{folder / 'prior.json'}: prior run did not finish; rerun `reliable-depth prior` to resume")
    return record
