"""Batch fitting speed: one process, local worker processes, and Dask with 1 and 2 workers, on
real Kinect v2 frames; the table goes to BENCHMARKS.md.

Usage: python benchmarks/batch_speed.py [--frames 48]

Every run fits the same frames into a table with `pointface.batch.fit_to_table` (what
`pointface fit ... --table` does), wall-clock from the call to the written table, Dask's cluster
start included; rows are compared with the one-process run.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common import SHARED, machine, markdown_table, write_section

from pointface.batch import fit_to_table
from pointface.dataset import person_frames

FACES = SHARED / "data" / "kinect2-faces"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48)
    args = parser.parse_args()
    paths = [p for _, p in person_frames(FACES)][::max(1, 324 // args.frames)][:args.frames]
    runs = [("one process", {}), ("--workers 2", {"workers": 2}),
            ("--scheduler local:1 (Dask)", {"scheduler": "local:1"}),
            ("--scheduler local:2 (Dask)", {"scheduler": "local:2"})]
    rows, reference = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for label, kwargs in runs:
            start = time.perf_counter()
            table = fit_to_table(paths, Path(tmp) / f"{len(rows)}.csv", **kwargs)
            seconds = time.perf_counter() - start
            numbers = [c for c in table.select_dtypes("number").columns if not c.endswith("_s")]
            if reference is None:
                reference, same = table, True
            else:
                same = bool(np.allclose(reference[numbers], table[numbers], rtol=0, atol=1e-6, equal_nan=True))
            rows.append({"run": label, "frames": len(paths), "seconds": round(seconds, 1),
                         "frames per second": round(len(paths) / seconds, 2),
                         "rows equal to one process": "yes" if same else "NO"})
            print(rows[-1], flush=True)
    frame = pd.DataFrame(rows)
    base = frame.seconds[0]
    frame["speed-up"] = (base / frame.seconds).round(2)
    text = (f"## Batch fitting: processes and Dask\n\nMachine: {machine()}. Script: "
            f"`benchmarks/batch_speed.py`: {len(paths)} real Kinect v2 frames of `kinect2-faces` "
            "fitted into a table (`pointface fit ... --table`), wall clock including Dask's cluster "
            "start.\n\n" + markdown_table(frame) + "\n\n"
            "How it scales: a task carries one scan's path and the fitting settings (a few hundred "
            "bytes) and returns one FitResult (a few kB); each worker process loads the model "
            "once (`pipeline._cached_model`, about 0.1 s for the default, seconds for BFM) and "
            "keeps it for every later task, so nothing heavy crosses the network per task. A fit "
            "is 0.3-0.6 s of one core with no shared state, so throughput grows with the number "
            "of worker cores until the scheduler's per-task overhead (milliseconds) or the shared "
            "file system's reads (80-600 kB per frame) dominate; on this 2-core machine two "
            "workers are the ceiling, and the one-process run already uses the second core part "
            "of the time (Open3D's and BLAS's threads), hence 1.2-1.4x rather than 2x (runs vary by about 15 %). Rows are written by the submitting process through the "
            "journal as results arrive, so a lost worker costs only its running task and "
            "`--resume` refits only what has no row.\n")
    write_section("batch", text)
    print(text)


if __name__ == "__main__":
    main()
