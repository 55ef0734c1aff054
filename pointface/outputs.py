"""The files a command writes, planned before the work starts and written all or none.

Each output's folder must exist and be writable and its name must have an extension we can
write, checked before anything is computed. Each file is first written under a temporary name in
its target folder (keeping the real extension, so format detection by name still works) and all
are renamed into place together when the command succeeds; on any failure the temporary files
are removed and nothing of the command's output is left behind.
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path

from .errors import InputError

JSON = (".json",)
MESH = (".ply",)
FIGURE = (".png", ".pdf", ".svg")
TABLE = (".csv",)
DEPTH_PNG = (".png",)


class OutputPlan:
    """Planned outputs: `OutputPlan(json=(path, JSON), plot=(path, FIGURE))`; None paths and
    "-" (standard output) are left out. Use as a context manager; `plan[name]` is where to write."""

    def __init__(self, *, inputs=(), **outputs):
        """`inputs`: the files the command reads (a scan, its sidecar, a landmark file); an
        output naming one of them is refused (a plot written over its own scan lost the scan)."""
        self.targets, self.temporary = {}, {}
        read = [Path(p).resolve() for p in inputs if p is not None]
        for name, (path, suffixes) in outputs.items():
            if path is None or str(path) == "-":
                continue
            path = Path(path)
            if path.resolve() in read:
                raise InputError(f"{path}: is one of this command's inputs; choose another name "
                                 "for the output")
            if path.suffix.lower() not in suffixes:
                what = "OUTPUT" if name == "output" else f"--{name.replace('_', '-')}"  # positional
                raise InputError(f"{path}: unknown file type for {what} (use {', '.join(suffixes)})")
            folder = path.resolve().parent
            if not folder.is_dir():
                raise InputError(f"{path}: the folder to write into does not exist")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise InputError(f"{path}: the folder to write into is not writable")
            if path.is_dir():
                raise InputError(f"{path}: is a directory, not a file to write")
            self.targets[name] = path
            self.temporary[name] = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.part{path.suffix}")

    def __contains__(self, name):
        return name in self.targets

    def __getitem__(self, name) -> Path:
        return self.temporary[name]

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, _):
        if exc_type is None:
            try:
                for name, tmp in self.temporary.items():
                    if tmp.exists():
                        os.replace(tmp, self.targets[name])
            except OSError as error:  # rare (the folder was checked): earlier renames stand
                self._discard()
                raise InputError(f"{self.targets[name]}: could not be written ({error.strerror})") from None
            return False
        self._discard()
        if isinstance(exc, OSError):
            raise InputError(f"{self._failed(exc)}: could not write the output "
                             f"({exc.strerror or exc})") from None
        return False

    def _failed(self, exc: OSError) -> str:
        """The planned output an OSError was about (by its temporary file's name, which a
        writer may have extended with its own temporary suffix), or all of them when it does not
        say."""
        failed = Path(exc.filename) if isinstance(exc.filename, (str, os.PathLike)) else None
        for name, tmp in self.temporary.items():
            if failed is not None and failed.parent == tmp.parent and failed.name.startswith(tmp.stem):
                return str(self.targets[name])
        return ", ".join(map(str, self.targets.values())) or "the output"

    def _discard(self):
        for tmp in self.temporary.values():
            try:
                tmp.unlink()
            except OSError:
                pass
