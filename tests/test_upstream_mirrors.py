"""Notice upstream changes to the code this package mirrors or reaches into.

Each entry is an upstream function whose behaviour a file here reproduces (attributed there) or whose private
interface it calls, with a hash of its source in the pinned versions (nerfstudio 1.1.5, gsplat 1.4.0). After an
upgrade this test fails and names what to re-read; update the mirror, then the hash.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect

import pytest

MIRRORS = {
    # reliable_depth/models/splatfacto_masked.py: get_outputs follows Splatfacto's step by step
    "nerfstudio.models.splatfacto:SplatfactoModel.get_outputs": "ebe38a3708f07ea5",
    # reliable_depth/trainer.py: save_checkpoint and _load_checkpoint extend nerfstudio's
    "nerfstudio.engine.trainer:Trainer.save_checkpoint": "ff574f972b4eeba0",
    "nerfstudio.engine.trainer:Trainer._load_checkpoint": "5019d2cbbacd0c13",
    # reliable_depth/data/dataparser.py: _load_3D_points reads the PLY with plyfile instead of open3d
    "nerfstudio.data.dataparsers.nerfstudio_dataparser:Nerfstudio._load_3D_points": "2e18fc65c27083c9",
    # reliable_depth/rasterizer.py: gsplat's rasterization interface and its internal steps on the CPU
    "gsplat.rendering:rasterization": "9fc4fe0c71af0549",
    "gsplat.rendering:_rasterization": "a98b85b3dfd93875",
    # reliable_depth/compat.py: the private gsplat torch reference functions the CPU rasterizer calls
    "gsplat.cuda._torch_impl:_quat_scale_to_covar_preci": "9c15ff905c4231fb",
    "gsplat.cuda._torch_impl:_fully_fused_projection": "f95ad237a6c895f5",
    "gsplat.cuda._torch_impl:_spherical_harmonics": "feaf3fcc82a4997a",
    "gsplat.cuda._torch_impl:_isect_tiles": "c9a0296d072c38d0",
}


def _source_hash(target: str) -> str:
    module, attr = target.split(":")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return hashlib.sha256(inspect.getsource(obj).encode()).hexdigest()[:16]


@pytest.mark.parametrize("target", sorted(MIRRORS))
def test_mirrored_upstream_code_is_unchanged(target):
    assert _source_hash(target) == MIRRORS[target], (
        f"{target} changed upstream: re-read it, update the code that mirrors it (see the comment above its entry "
        "in this file), then the hash"
    )


def test_compat_lists_every_private_gsplat_function_pinned_here():
    from reliable_depth.compat import GSPLAT_TORCH_IMPL_FUNCTIONS

    pinned = {t.split(":")[1] for t in MIRRORS if t.startswith("gsplat.cuda._torch_impl:")}
    assert set(GSPLAT_TORCH_IMPL_FUNCTIONS) <= pinned


def test_the_hash_notices_a_change():
    """The check itself can fail: a different source gives a different hash."""
    src = inspect.getsource(importlib.import_module("reliable_depth.compat").register_prebuilt_gsplat)
    assert hashlib.sha256(src.encode()).hexdigest() != hashlib.sha256((src + "#").encode()).hexdigest()
