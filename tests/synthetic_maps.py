"""Synthetic coarse maps for the candidate-search tests: Gaussian emitters on a flat
background (counts/s), on a pixel grid in µm."""

from __future__ import annotations

import numpy as np

#: The lateral PSF sigmas (µm) and the background (counts/s) the map tests use.
SIG = np.array([0.12, 0.10])
BG = 1100.0


def render(x, y, emitters, bg=BG):
    """Rate map (counts/s): background plus Gaussian emitters (x, y, peak rate above bg)."""
    xx, yy = np.meshgrid(x, y)
    img = np.full(xx.shape, bg)
    for ex, ey, a in emitters:
        img += a * np.exp(-0.5 * (((xx - ex) / SIG[0]) ** 2 + ((yy - ey) / SIG[1]) ** 2))
    return img
