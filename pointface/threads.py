"""One OpenMP / BLAS thread per fitting process.

A fit's ICPs, k-d trees and 27 x 27 solves are too small to gain from threads: 27 real Kinect v2
frames took 8.2 s of wall clock (14.8 s of CPU) with the default two threads and 7.5 s (9.2 s of
CPU) with one, on this project's 2-core benchmark machine. Parallelism pays across scans instead
(`--workers`, `--scheduler`; Dask's workers are single-threaded the same way). The variables are
read when numpy and Open3D load, so this must run first; a value the user set is kept.
"""
from __future__ import annotations

import os

VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_defaults() -> None:
    """Set each variable to 1 unless it is set already (for this process and its children; a
    worker pool's initializer, see pipeline.local_pool)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")

