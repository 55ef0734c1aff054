"""Datasets of many scans: the `person/frame.png` folder layout, and fits as one table row each.

A fit table (pandas DataFrame; CSV or Parquet on disk) holds per scan: the file, the person, the status and
reasons, the quality weight, the identity coefficients a1..aN, the expression coefficients
e1..eM, the identity surface s1..sC (mm; fitting/identity_surface.py), the pose, the main checks and timings. It is plain data: reading one back executes
nothing, and recognition can be re-run on it without fitting again.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

SCAN_SUFFIXES = (".png", ".npy")


def person_frames(folder) -> list[tuple[str, Path]]:
    """(person, scan path) for every scan in `folder/person/…`, people and frames sorted by name
    (frames in natural order: 2.png before 10.png)."""
    import re

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of person/frame scans")

    def natural(p: Path):
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]

    out = []
    for person in sorted(d for d in folder.iterdir() if d.is_dir() and not d.name.startswith(".")):
        frames = sorted((f for f in person.iterdir() if f.suffix.lower() in SCAN_SUFFIXES
                         and f.is_file()), key=natural)
        out.extend((person.name, f) for f in frames)
    if not out:
        raise InputError(f"{folder}: no person/frame scans ({', '.join(SCAN_SUFFIXES)}) in it")
    return out


def scans_unlike_folder(fits, folder) -> str | None:
    """How a fit table's scans differ from `folder`'s person/frame scans (`person_frames`),
    said in one phrase, or None when they are the same: a table kept for reruns must be of
    the folder it is evaluated for."""

    def key(path):  # person/frame: the table may have been written from another directory
        path = Path(path)
        return path.parent.name, path.name

    frames = {key(p): p for _, p in person_frames(folder)}
    held = {key(p) for p in fits.scan.astype(str)}
    if held != set(frames):
        missing, extra = len(set(frames) - held), len(held - set(frames))
        parts = ([f"{missing} of the folder's {len(frames)} scans have no row"] if missing else []) \
            + ([f"{extra} of its rows are of scans the folder does not have"] if extra else [])
        return f"it holds the fits of other scans than {folder}'s ({', '.join(parts)})"
    if "sha256" in fits:  # tables written before session 19 have no hashes: names only
        changed = [scan for scan, sha in zip(fits.scan.astype(str), fits.sha256)
                   if isinstance(sha, str) and sha != scan_sha256(frames[key(scan)])]
        if changed:
            return (f"{len(changed)} of its rows were fitted to other files than the folder's "
                    f"scans of those names (by content; the first: {changed[0]})")
    return None


def quality_weight(result) -> float:
    """How much a fit counts in recognition, in (0, 1]: the share of the face's vertices that
    met the scan within the inlier distance, times a factor falling with the robust residual
    (1 at 0 mm, 1/2 at 2 mm). A fit that is not ok counts 0."""
    if not result.ok:
        return 0.0
    inliers = float(result.checks.get("inlier_share", 1.0))
    residual = float(result.checks.get("robust_residual_mm", 0.0))
    return float(np.clip(inliers / (1.0 + (residual / 2.0) ** 2), 1e-3, 1.0))


def fit_row(result, *, person: str | None = None, error: str | None = None, scan: str = "") -> dict:
    """One table row for a FitResult (or for a scan that could not be read: `error`)."""
    from .fitting.quality import enrollable

    row = {"scan": scan or (result.scan if result is not None else ""), "person": person}
    if result is None:
        return {**row, "status": "error", "reasons": error or "", "quality": 0.0, "enrollable": False}
    row.update({"status": result.status, "reasons": "; ".join(result.reasons),
                "quality": quality_weight(result), "enrollable": bool(enrollable(result)),
                "method": result.method,
                "model_fingerprint": result.model_fingerprint,
                "camera_source": result.camera.get("source", "")})
    if result.ok:
        row.update({f"a{i + 1}": float(a) for i, a in enumerate(result.shape_coefficients)})
        row.update({f"e{i + 1}": float(e) for i, e in enumerate(result.expression_coefficients)})
        row.update({f"s{i + 1}": float(h) for i, h in enumerate(result.identity_surface)})
        if result.identity_surface:  # surfaces of another definition do not compare
            row["surface_version"] = result.identity_surface_version
        row.update({f"rotation_{a}_deg": float(v) for a, v in zip("xyz", result.pose.rotation_deg)})
        row.update({f"translation_{a}_mm": float(v) for a, v in zip("xyz", result.pose.translation_mm)})
        row["scale"] = float(result.pose.scale)
        for key in ("rmse_mm", "coverage", "relative_error_percent"):
            row[key] = float(result.metrics.get(key, np.nan))
    for key in ("inlier_share", "robust_residual_mm"):
        if result.checks.get(key) is not None:  # None: too few inliers to tell (quality.py)
            row[key] = float(result.checks[key])
    row.update({k: float(v) for k, v in result.timings.items()})
    return row


def to_frame(results, people=None):
    """A pandas DataFrame of FitResults (or of fit_many's (path, result, error) items), one
    fit-table row each; `people`: the person of each, optional."""
    import pandas as pd

    rows = []
    for i, item in enumerate(results):
        person = people[i] if people is not None else None
        if isinstance(item, tuple):
            path, result, error = item
            rows.append(fit_row(result, person=person, error=error, scan=str(path)))
        else:
            rows.append(fit_row(item, person=person))
    return pd.DataFrame(rows)


def coefficient_matrix(table, prefix: str = "a") -> np.ndarray:
    """The (n, k) block of columns a1..ak (or e1..ek, s1..sk) of a fit table."""
    columns = sorted((c for c in table.columns if c.startswith(prefix) and c[len(prefix):].isdigit()),
                     key=lambda c: int(c[len(prefix):]))
    return table[columns].to_numpy(float)


def read_fit_table(path):
    """A fit table (CSV or Parquet by the name) as written by `write_fit_table`."""
    import pandas as pd

    path = Path(path)
    try:
        if path.suffix.lower() == ".parquet":
            table = pd.read_parquet(path)
        else:  # text columns stay text ("007" is a person, not 7)
            table = pd.read_csv(path, dtype={"scan": str, "person": str, "status": str, "reasons": str,
                                             "method": str, "model_fingerprint": str, "sha256": str,
                                             "fit_settings": str})
    except FileNotFoundError:
        raise InputError(f"{path}: fit table not found") from None
    except ImportError:
        raise InputError(f"{path}: reading Parquet needs pyarrow (pip install 'pointface[parquet]')") from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise InputError(f"{path}: not a readable fit table ({exc.__class__.__name__})") from None
    missing = {"scan", "person", "status", "quality"} - set(table.columns)
    if missing:
        raise InputError(f"{path}: not a pointface fit table (no column {', '.join(sorted(missing))})")
    return table


def write_fit_table(table, path) -> None:
    """Write a fit table as CSV or Parquet by the name, atomically (a temporary name in the same
    folder with the same extension, renamed)."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.part{path.suffix}")
    try:
        if path.suffix.lower() == ".parquet":
            table.to_parquet(tmp, index=False)
        else:
            table.to_csv(tmp, index=False)
        os.replace(tmp, path)
    except ImportError:
        raise InputError(f"{path}: writing Parquet needs pyarrow (pip install 'pointface[parquet]')") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def fit_dataset(pairs, model_path="default", options=None, *, intrinsics_spec=None,
                preprocessing=None, workers: int = 1, on_done=None):
    """Fit every (person, path) of `pairs` (see `person_frames`); one fit-table row each, in order.
    A scan that cannot be read is a row with status "error", not an exception."""
    import pandas as pd

    from .depth import Preprocessing
    from .fitting import FitOptions
    from .pipeline import fit_many

    pairs = list(pairs)
    results = fit_many([p for _, p in pairs], model_path, options or FitOptions(components=20),
                       intrinsics_spec=intrinsics_spec, preprocessing=preprocessing or Preprocessing(),
                       workers=workers, on_done=on_done)
    return pd.DataFrame([{**fit_row(result, person=person, error=error, scan=str(path)),
                          "sha256": scan_sha256(path)}
                         for (person, _), (path, result, error) in zip(pairs, results)])


def scan_sha256(path):
    """The scan's content hash (a reused table is checked against it), None if unreadable."""
    from .safeio import file_sha256

    try:
        return file_sha256(path)
    except OSError:
        return None
