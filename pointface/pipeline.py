"""From a scan file to a FitResult: load, pre-process, fit. The one place that joins the layers."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from .camera import Intrinsics
from .depth import DepthMap, Preprocessing, band_range_mm, load_depth, preprocess
from .errors import InputError
from .fitting import FitOptions, FitResult, fit
from .models import MorphableModel


def load_landmarks(path) -> dict:
    """Reference points {name: (u, v)} from a JSON file, in the scan's pixel coordinates."""
    import json

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: landmark file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable JSON landmark file ({exc})") from None
    if isinstance(data, dict) and "landmarks_px" in data:  # a synth truth file works as is
        data = data["landmarks_px"]
    try:
        return {str(k): (float(v[0]), float(v[1])) for k, v in data.items()}
    except (AttributeError, TypeError, IndexError, ValueError):
        raise InputError(f"{path}: expected {{\"nose_tip\": [u, v], ...}} pixel positions") from None


def fit_file(path, model: MorphableModel, options: FitOptions = FitOptions(), *,
             intrinsics: Intrinsics, preprocessing: Preprocessing = Preprocessing(),
             progress=None) -> tuple[FitResult, DepthMap]:
    """Load a depth file, crop it as `preprocessing` says and fit `model` to it.

    Returns the FitResult (timings: fit_s the fit alone, total_s with loading and cropping) and
    the pre-processed depth map it was fitted to.
    """
    start = time.perf_counter()
    depth = load_depth(path, intrinsics)
    face = preprocess(depth, preprocessing)
    result = fit(face, model, options, range_mm=band_range_mm(preprocessing, face), progress=progress)
    timings = {**result.timings, "total_s": time.perf_counter() - start}
    return replace(result, timings=timings, scan=str(path)), face
