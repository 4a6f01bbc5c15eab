"""How many sweep jobs the local-gpus executor runs on each visible GPU (`jobs_per_gpu: auto`)."""

from __future__ import annotations

import subprocess
from typing import List, Optional


def _visible_devices() -> List[Optional[str]]:
    """CUDA device indices visible to this process ([None] when there is none: jobs then run on the CPU)."""
    import torch

    n = torch.cuda.device_count()
    return [str(i) for i in range(n)] if n else [None]


def free_gpu_memory(device: str) -> Optional[int]:
    """Free memory of a GPU in bytes, from nvidia-smi (no CUDA context in this process), else None."""
    try:
        out = subprocess.run(
            ["nvidia-smi", f"--id={device}", "--query-gpu=memory.free", "--format=csv,noheader,nounits"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        return int(out.stdout.strip().splitlines()[0]) * (1 << 20)
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


CUDA_CONTEXT_BYTES = 1 << 30
"""Memory a training process holds beyond torch's allocations (CUDA context, cuBLAS workspaces, gsplat)."""


def auto_jobs_per_gpu(peak_bytes: Optional[int], free_bytes: Optional[int], limit: int = 8) -> int:
    """Jobs per GPU from one job's measured peak and the card's free memory (90 %), at least 1, at most `limit`."""
    if not peak_bytes or not free_bytes:
        return 1
    return max(1, min(limit, int(0.9 * free_bytes // (peak_bytes + CUDA_CONTEXT_BYTES))))
