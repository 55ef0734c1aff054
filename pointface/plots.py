"""Figures: the thesis's scan | fitted depth | residual panels, and the recognition plots.

Built with matplotlib's object API (`matplotlib.figure.Figure`), never pyplot: importing or
calling these does not switch the user's backend (a notebook's inline plots keep working), and
each function returns its Figure (shown inline in a notebook) and saves it when given a path."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def save_figure(fig, path) -> None:
    """Save atomically: a failed write leaves no half a PNG behind."""
    path = Path(path)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    tmp.replace(path)


def fit_figure(scan_mm: np.ndarray, model_mm: np.ndarray, path=None, *, title: str = "",
               limit_mm: float = 10.0, axes=None):
    """Scan | fitted model depth | residual (scan - model) heat map with a colour bar in mm.

    scan_mm, model_mm : (H, W) depth in mm, NaN (or 0 in the scan) where there is none.
    """
    scan = np.where(scan_mm > 0, scan_mm, np.nan)
    both = np.concatenate([scan[np.isfinite(scan)], model_mm[np.isfinite(model_mm)]])
    lo, hi = (np.percentile(both, [1, 99]) if both.size else (0, 1))
    if axes is None:
        fig = _figure(figsize=(12, 4.6))
        axes = fig.subplots(1, 3)
    else:  # three axes of the caller's figure (a notebook's plt.subplots(1, 3))
        fig = axes[0].figure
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
    if path is not None:
        save_figure(fig, path)
    return fig


def recognition_figure(scores, classifier: str = "whitened", path=None, *, axes=None):
    """Confusion matrix of one classifier's known probes, and the open-set DET curve of every
    classifier: known probes missed (not identified, or rejected) against strangers accepted,
    as the gate's evidence threshold is swept. `scores` as `evaluation.open_set_protocol` returns."""
    import numpy as np

    if axes is None:
        fig = _figure(figsize=(12, 5))
        ax1, ax2 = fig.subplots(1, 2)
    else:  # two axes of the caller's figure
        ax1, ax2 = axes
        fig = ax1.figure
    part = scores[(scores.classifier == classifier) & scores.enrolled]
    labels = sorted(set(part.truth) | set(part.best))
    index = {label: i for i, label in enumerate(labels)}
    matrix = np.zeros((len(labels), len(labels)), int)
    for t, b in zip(part.truth, part.best):
        matrix[index[t], index[b]] += 1
    ax1.imshow(matrix, cmap="Blues")
    ax1.set_xticks(range(len(labels)), labels, rotation=60, fontsize=7)
    ax1.set_yticks(range(len(labels)), labels, fontsize=7)
    for (i, j), n in np.ndenumerate(matrix):
        if n:
            ax1.text(j, i, str(n), ha="center", va="center", fontsize=7)
    ax1.set_xlabel("best match")
    ax1.set_ylabel("true person")
    ax1.set_title(f"confusion of known probes (all folds), {classifier}")
    for name, group in scores.groupby("classifier", sort=False):
        known, strangers = group[group.enrolled], group[~group.enrolled]
        if not len(known) or not len(strangers):
            continue
        limits = np.concatenate([[-np.inf], np.sort(group.evidence.unique()), [np.inf]])
        fpir = [np.mean(strangers.evidence >= t) for t in limits]
        fnir = [1 - np.mean(known.correct & (known.evidence >= t)) for t in limits]
        ax2.plot(fpir, fnir, label=name)
    ax2.set_xlabel("false positive identification rate (strangers accepted)")
    ax2.set_ylabel("false negative identification rate (known probes missed)")
    ax2.set_xlim(0, 1)
    ax2.set_ylim(0, 1)
    ax2.set_title("open-set DET (gate evidence swept)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
    return fig
