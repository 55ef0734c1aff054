"""One OpenMP / BLAS thread per fitting process.

A fit's ICPs, k-d trees and 27 x 27 solves are too small to gain from threads: 27 real Kinect v2
frames took 8.2 s of wall clock (14.8 s of CPU) with the default two threads and 7.5 s (9.2 s of
CPU) with one, on this project's 2-core benchmark machine. Parallelism pays across scans instead
(`--workers`, `--scheduler`; Dask's workers are single-threaded the same way). The variables are
read when numpy and Open3D load, so this must run first; a value the user set is kept.
"""
from __future__ import annotations

import os
from contextlib import contextmanager

VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_defaults() -> None:
    """Set each variable to 1 unless it is set already (for this process and its children)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")


@contextmanager
def single_threaded_children():
    """Within the block, processes started from here get one thread each (unless the user set
    the variables); the parent's own environment is restored afterwards."""
    saved = {name: os.environ.get(name) for name in VARIABLES}
    single_threaded_defaults()
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
