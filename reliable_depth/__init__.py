"""reliable-depth: reliability-masked monocular depth supervision for sparse-view Splatfacto and Mip-NeRF-360."""

from reliable_depth.compat import allow_numpy_scalars_in_checkpoints

__version__ = "0.1.0"

allow_numpy_scalars_in_checkpoints()
