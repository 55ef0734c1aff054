"""Shared fixtures: the project's own default model and scans made by its simulator; ../shared
fixtures are skipped cleanly where that folder is absent (as on a user's machine)."""
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
ICT = SHARED / "models" / "ict-facekit" / "FaceXModel"
STATISMO = SHARED / "models" / "statismo"


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    import os

    os.environ.setdefault("POINTFACE_CACHE", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="session")
def procedural_model(_cache):
    from pointface.models import load_model

    return load_model("procedural")


@pytest.fixture(scope="session")
def ict_model():
    if not ICT.exists():
        pytest.skip("../shared/models/ict-facekit is absent")
    from pointface.models import load_model

    return load_model(ICT)


@pytest.fixture(scope="session")
def synthetic_scan(procedural_model):
    """(uint16 depth, truth) of a random default-model face."""
    from pointface.synth import synthesize

    return synthesize(procedural_model, rng=np.random.default_rng(11))


def write_png(path, array):
    from PIL import Image

    Image.fromarray(array).save(path)
    return path
