"""RGB frames for ``render_mode="rgb_array"``: the focal-plane image on a log scale beside the
residual phase, each with its own colour scale, with a thin separator."""

from __future__ import annotations

import numpy as np

PANEL = 264  # pixels per panel side (33 focal pixels x 8)
LOG_FLOOR = 1e-5  # dynamic range of the focal-plane panel, relative to the ideal peak


def _resample(array: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour resampling of a 2-D array to size x size."""
    rows = np.arange(size) * array.shape[0] // size
    cols = np.arange(size) * array.shape[1] // size
    return array[np.ix_(rows, cols)]


def _colour(values: np.ndarray, cmap_name: str, valid: np.ndarray | None = None) -> np.ndarray:
    from matplotlib import colormaps

    rgb = colormaps[cmap_name](np.clip(values, 0.0, 1.0))[..., :3]
    if valid is not None:
        rgb[~valid] = 0.15  # dark grey outside the pupil
    return (rgb * 255).astype(np.uint8)


def render_frame(image: np.ndarray, residual_phase_nm: np.ndarray) -> np.ndarray:
    """(PANEL, 2 * PANEL + 4, 3) uint8: log10 image in [1e-5, 1] (inferno) | residual phase (RdBu,
    symmetric around zero, scaled to the frame's own peak)."""
    log_image = (np.log10(np.maximum(image, LOG_FLOOR)) - np.log10(LOG_FLOOR)) / -np.log10(LOG_FLOOR)
    left = _colour(_resample(log_image, PANEL), "inferno")
    valid = np.isfinite(residual_phase_nm)
    peak = np.nanmax(np.abs(residual_phase_nm)) if valid.any() else 1.0
    scaled = 0.5 + 0.5 * np.nan_to_num(residual_phase_nm) / max(peak, 1e-9)
    right = _colour(_resample(scaled, PANEL), "RdBu_r", _resample(valid, PANEL))
    separator = np.full((PANEL, 4, 3), 255, dtype=np.uint8)
    return np.concatenate([left, separator, right], axis=1)
