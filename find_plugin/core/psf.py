"""The point spread function in normalised coordinates.

Positions are normalised per axis, u = (r - r_emitter) / sigma, so an anisotropic PSF
(sigma_x, sigma_y, sigma_z differ) becomes the unit Gaussian g(u) = exp(-|u|^2 / 2), with
g = 1 at the emitter (intensity normalised to the peak rate I_max).
"""

from __future__ import annotations

import numpy as np


def gaussian_psf(u: np.ndarray) -> np.ndarray:
    """Return the normalised intensity exp(-|u|^2/2) for positions ``u`` of shape (..., 3)."""
    u = np.asarray(u, dtype=float)
    return np.exp(-0.5 * np.einsum("...i,...i->...", u, u))
