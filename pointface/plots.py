"""Figures (matplotlib, Agg): the thesis's scan | fitted depth | residual panels, and more."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> None:
    """Save atomically: a failed write leaves no half a PNG behind."""
    path = Path(path)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    tmp.replace(path)


def fit_figure(scan_mm: np.ndarray, model_mm: np.ndarray, path, *, title: str = "",
               limit_mm: float = 10.0) -> None:
    """Scan | fitted model depth | residual (scan - model) heat map with a colour bar in mm.

    scan_mm, model_mm : (H, W) depth in mm, NaN (or 0 in the scan) where there is none.
    """
    plt = _pyplot()
    scan = np.where(scan_mm > 0, scan_mm, np.nan)
    both = np.concatenate([scan[np.isfinite(scan)], model_mm[np.isfinite(model_mm)]])
    lo, hi = (np.percentile(both, [1, 99]) if both.size else (0, 1))
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.6))
    for ax, image, name in ((axes[0], scan, "scan"), (axes[1], model_mm, "fitted model")):
        im = ax.imshow(image, cmap="viridis_r", vmin=lo, vmax=hi)
        ax.set_title(f"{name} depth")
        ax.set_axis_off()
    fig.colorbar(im, ax=axes[:2], shrink=0.8, label="depth (mm)")
    residual = scan - model_mm
    im = axes[2].imshow(residual, cmap="RdBu_r", vmin=-limit_mm, vmax=limit_mm)
    axes[2].set_title("residual scan - model")
    axes[2].set_axis_off()
    fig.colorbar(im, ax=axes[2], shrink=0.8, label="mm")
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    plt.close(fig)
