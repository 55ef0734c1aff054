"""Reading the files a user hands us, with limits: a regular file (not a FIFO, a device or a
folder: those hang or mean something else), a bounded size, JSON of bounded size and depth.
Every failure is an InputError naming the file, never a traceback or a hang."""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from .errors import InputError

MAX_JSON_BYTES = 1 << 20        # intrinsics, landmarks: a few hundred bytes in practice
MAX_SCAN_BYTES = 1 << 30        # a 16-bit 4K depth map is 16 MB; 1 GiB is far beyond any sensor
MAX_PIXELS = 4096 * 4096        # depth sensors deliver 0.2-1 megapixels


def regular_file(path, what: str = "file", max_bytes: int | None = None) -> Path:
    """`path` as a Path when it names a readable regular file of at most `max_bytes`."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise InputError(f"{_short(path)}: cannot read the {what} ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise InputError(f"{path}: is a directory, expected a {what}")
    if not stat.S_ISREG(info.st_mode):
        raise InputError(f"{path}: not a regular file (a pipe or a device), expected a {what}")
    if max_bytes is not None and info.st_size > max_bytes:
        raise InputError(f"{path}: {info.st_size} bytes, more than a {what} can be "
                         f"({max_bytes} at most)")
    return path


def file_sha256(path) -> str:
    """The hex SHA-256 of a file's bytes: what galleries and fit tables know a scan by."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_json(path, what: str = "JSON file"):
    """The parsed content of a small JSON file (strict: no NaN or infinity literals)."""
    path = regular_file(path, what, MAX_JSON_BYTES)
    try:
        text = path.read_bytes().decode("utf-8")
        return json.loads(text, parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a readable {what} (not UTF-8 text)") from None
    except RecursionError:
        raise InputError(f"{path}: not a readable {what} (nested too deeply)") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable {what} ({exc})") from None


def _no_constant(name):
    raise ValueError(f"{name} is not a number JSON allows")


def _short(path: Path) -> str:
    text = str(path)
    return text if len(text) <= 120 else text[:60] + "..." + text[-40:]
