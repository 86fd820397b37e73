"""numba kernels (``@njit(cache=True, nogil=True)``) and their numpy twins (``reference``).

Modules: ``image`` (pyramid downsampling, gradients, bilinear sampling), ``photometric``
(direct-alignment residuals, Jacobians, normal equations, one-level LM), ``flownorm`` (the
FlowNorm factor), ``coarse_depth`` (tracking-reference point sets), ``reference`` (twins).
"""

from flownorm_vo.kernels.flownorm import flownorm_factor, flownorm_factors
from flownorm_vo.kernels.image import bilinear3, sample_bilinear3

__all__ = ["bilinear3", "flownorm_factor", "flownorm_factors", "sample_bilinear3"]
