"""dipole-rs: consistent, outward-facing normals for unoriented point clouds.

Implements *Orienting Point Clouds with Dipole Propagation* (Metzer et al., ACM TOG 2021)
with a Rust core: jet normals, voxel patches, patch coherence, dipole propagation, diffusion
and a winding-number global sign.

>>> import dipole_rs
>>> normals = dipole_rs.orient(points)          # (n, 3) float32, outward
"""

from ._core import DipoleRsError
from .field import dipole_field, winding_number
from .pipeline import Orientation, auto_k, estimate_normals, orient, orient_detailed, transfer_orientation
from ._interop import orient_open3d
from .preview import render_preview
from .reconstruct import reconstruct

__all__ = ["orient", "orient_detailed", "Orientation", "transfer_orientation", "estimate_normals", "auto_k", "winding_number", "dipole_field", "DipoleRsError",
           "reconstruct", "orient_open3d", "render_preview"]
from ._version import __version__  # noqa: E402  (Cargo.toml's, via the installed metadata)
