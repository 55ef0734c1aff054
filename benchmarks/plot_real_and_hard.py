"""Plot the real-frame and hard-simulation results (from benchmarks/out/*.csv, written by
real_frames.py and hard_sim.py) as benchmarks/real_and_hard.png.

Usage: python benchmarks/plot_real_and_hard.py
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # a script writing a file, not a library: the backend is ours to choose

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from common import ROOT

OUT = ROOT / "benchmarks" / "out"


def main():
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, style in (("default", "-"), ("procedural", "--")):
        path = OUT / f"real_frames_{name}.csv"
        if not path.exists():
            continue
        t = pd.read_csv(path)
        for subset, label in ((t, "all frames"), (t[t.status == "ok"], "fits reported ok")):
            e = np.sort(subset.nose_tip_mm.fillna(1e9).to_numpy())
            left.plot(e, np.arange(1, len(e) + 1) / len(t), style,
                      label=f"{name} model, {label}")
    left.axvline(10, color="grey", lw=0.8)
    left.set(xlim=(0, 40), ylim=(0, 1), xlabel="fitted nose tip to labelled nose tip (mm, 3-D)",
             ylabel="share of the 324 frames", title="real Kinect v2 frames (kinect2-faces)")
    left.legend(fontsize=8)
    path = OUT / "hard_sim_ICT.csv"
    if path.exists():
        t = pd.read_csv(path)
        ok = t.status == "ok"
        right.scatter(t.yaw_abs_deg[ok], t.shape_rmse_mm[ok], s=14, label="ok")
        refused = t[~ok]
        right.scatter(refused.yaw_abs_deg, np.full(len(refused), 4.6), marker="x", s=14,
                      color="tab:red", label="refused (shown at the top)")
        right.axhline(3, color="grey", lw=0.8)
        right.set(ylim=(0, 5), xlabel="|yaw| (deg)", ylabel="inner-face shape RMSE (mm)",
                  title="hard simulated frames, ICT fitted with ICT")
        right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ROOT / "benchmarks" / "real_and_hard.png", dpi=90)


if __name__ == "__main__":
    main()
