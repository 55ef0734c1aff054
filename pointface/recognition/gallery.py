"""The gallery: enrolled people and their fitted scans in a SQLite database.

Writes are transactions (a failed enrolment leaves the gallery as it was); WAL and a busy
timeout let two processes enrol at once; the model's fingerprint is stored so that a gallery
fitted with one model refuses probes fitted with another; `schema_version` allows migrations.
The trained classifier is cached in the database, keyed by the gallery's content, so that
identification does not retrain on every probe.
"""
from __future__ import annotations

import datetime
import json
import pickle
import sqlite3
from pathlib import Path

import numpy as np

from ..errors import GalleryError

SCHEMA_VERSION = 1
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS people (
    id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, created TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS scans (
    id INTEGER PRIMARY KEY,
    person_id INTEGER NOT NULL REFERENCES people(id) ON DELETE CASCADE,
    path TEXT NOT NULL, sha256 TEXT NOT NULL,
    coefficients TEXT NOT NULL, pose TEXT NOT NULL, metrics TEXT NOT NULL,
    method TEXT NOT NULL, model_fingerprint TEXT NOT NULL, fitted_at TEXT NOT NULL,
    UNIQUE (person_id, sha256));
CREATE TABLE IF NOT EXISTS classifiers (
    name TEXT PRIMARY KEY, content TEXT NOT NULL, threshold REAL NOT NULL, blob BLOB NOT NULL);
"""


def default_path() -> Path:
    import os

    import platformdirs

    env = os.environ.get("POINTFACE_DB")
    return Path(env) if env else Path(platformdirs.user_data_dir("pointface")) / "gallery.sqlite"


def file_sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Gallery:
    """A gallery database at `path` (created on first write)."""

    def __init__(self, path, *, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.exists():
            raise GalleryError(f"{self.path}: no gallery here yet (enrol someone first)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            self.db.execute("PRAGMA busy_timeout = 30000")
            self.db.execute("PRAGMA foreign_keys = ON")
            self.db.execute("PRAGMA journal_mode = WAL")
            with self._transaction():
                # One statement at a time: executescript() would commit behind our back.
                for statement in SCHEMA.split(";"):
                    if statement.strip():
                        self.db.execute(statement)
                if self.meta("schema_version") is None:
                    self._set_meta("schema_version", str(SCHEMA_VERSION))
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: not a pointface gallery ({exc})") from None
        version = int(self.meta("schema_version"))
        if version > SCHEMA_VERSION:
            raise GalleryError(f"{self.path}: gallery schema {version} is newer than this pointface "
                               f"({SCHEMA_VERSION}); upgrade pointface")

    def close(self):
        self.db.close()

    def _transaction(self):
        db = self.db

        class _Tx:
            def __enter__(self):
                db.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, *_):
                db.execute("ROLLBACK" if exc_type else "COMMIT")
                return False

        return _Tx()

    # ---- meta -----------------------------------------------------------------------------
    def meta(self, key):
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def _set_meta(self, key, value):
        self.db.execute("INSERT INTO meta(key, value) VALUES(?, ?) ON CONFLICT(key) DO UPDATE "
                        "SET value = excluded.value", (key, str(value)))

    def settings(self) -> dict:
        """Model and fitting settings the gallery was built with (empty for a new gallery)."""
        raw = self.meta("settings")
        return json.loads(raw) if raw else {}

    def check_model(self, fingerprint: str):
        settings = self.settings()
        if settings and settings["model_fingerprint"] != fingerprint:
            raise GalleryError(f"{self.path}: the gallery was fitted with model "
                               f"{settings['model_path']} ({settings['model_fingerprint']}), not "
                               f"this one ({fingerprint}); pass --model {settings['model_path']}"
                               + (" (galleries made before pointface 0.2 with the default model: "
                                  "--model procedural)" if settings["model_path"] == "default" else ""))

    # ---- writing --------------------------------------------------------------------------
    def enrol(self, person: str, fits: list, settings: dict) -> tuple[int, list]:
        """Store fits under `person`, all or nothing. `fits` is a list of (path, file sha256,
        FitResult); a file already stored for this person is skipped. Returns (added, duplicates)."""
        if not person or not person.strip():
            raise GalleryError("a person needs a non-empty name")
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        added, duplicates = 0, []
        try:
            with self._transaction():
                current = self.settings()
                if current and current["model_fingerprint"] != settings["model_fingerprint"]:
                    raise GalleryError(f"{self.path}: the gallery was fitted with model "
                                       f"{current['model_path']}, not {settings['model_path']}")
                if not current:
                    self._set_meta("settings", json.dumps(settings))
                self.db.execute("INSERT OR IGNORE INTO people(name, created) VALUES(?, ?)", (person, now))
                pid = self.db.execute("SELECT id FROM people WHERE name = ?", (person,)).fetchone()[0]
                for path, sha, result in fits:
                    cur = self.db.execute(
                        "INSERT OR IGNORE INTO scans(person_id, path, sha256, coefficients, pose, "
                        "metrics, method, model_fingerprint, fitted_at) VALUES(?,?,?,?,?,?,?,?,?)",
                        (pid, str(path), sha, json.dumps(list(result.shape_coefficients)),
                         json.dumps(result.pose.to_dict()), json.dumps(result.metrics),
                         result.method, result.model_fingerprint, now))
                    if cur.rowcount:
                        added += 1
                    else:
                        duplicates.append(str(path))
                if not self.db.execute("SELECT 1 FROM scans WHERE person_id = ?", (pid,)).fetchone():
                    self.db.execute("DELETE FROM people WHERE id = ?", (pid,))
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: could not write the gallery ({exc})") from None
        return added, duplicates

    def has_scan(self, person: str, sha: str) -> bool:
        return self.db.execute("SELECT 1 FROM scans JOIN people ON people.id = person_id "
                               "WHERE name = ? AND sha256 = ?", (person, sha)).fetchone() is not None

    def remove(self, person: str) -> int:
        with self._transaction():
            row = self.db.execute("SELECT id FROM people WHERE name = ?", (person,)).fetchone()
            if row is None:
                raise GalleryError(f"{self.path}: no person {person!r} in the gallery")
            n = self.db.execute("DELETE FROM scans WHERE person_id = ?", (row[0],)).rowcount
            self.db.execute("DELETE FROM people WHERE id = ?", (row[0],))
        return n

    # ---- reading --------------------------------------------------------------------------
    def people(self) -> list[tuple[str, int]]:
        return self.db.execute("SELECT name, COUNT(scans.id) FROM people LEFT JOIN scans ON "
                               "scans.person_id = people.id GROUP BY people.id ORDER BY name").fetchall()

    def scans(self, person: str | None = None) -> list[dict]:
        query = ("SELECT name, path, sha256, coefficients, pose, metrics, method, fitted_at FROM scans "
                 "JOIN people ON people.id = person_id")
        rows = self.db.execute(query + (" WHERE name = ?" if person else "") + " ORDER BY name, scans.id",
                               (person,) if person else ()).fetchall()
        if person and not rows:
            raise GalleryError(f"{self.path}: no person {person!r} in the gallery")
        return [{"person": r[0], "path": r[1], "sha256": r[2], "coefficients": json.loads(r[3]),
                 "pose": json.loads(r[4]), "metrics": json.loads(r[5]), "method": r[6],
                 "fitted_at": r[7]} for r in rows]

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Identity coefficients X (n, k) and person names y (n,) of every enrolled scan."""
        rows = self.db.execute("SELECT name, coefficients FROM scans JOIN people ON "
                               "people.id = person_id ORDER BY scans.id").fetchall()
        if not rows:
            raise GalleryError(f"{self.path}: the gallery is empty; enrol people first")
        return np.array([json.loads(r[1]) for r in rows], float), np.array([r[0] for r in rows])

    def content_key(self) -> str:
        row = self.db.execute("SELECT COUNT(*), COALESCE(MAX(id), 0), COALESCE(SUM(id), 0) FROM scans").fetchone()
        return f"{row[0]}:{row[1]}:{row[2]}"

    # ---- the trained classifier, cached -----------------------------------------------------
    def trained(self, name: str, target_frr: float):
        """(classifier, threshold) for the current content, training and calibrating if needed."""
        from .classifiers import make_classifier
        from .openset import calibrate_threshold

        key = f"{self.content_key()}:{target_frr}"
        row = self.db.execute("SELECT content, threshold, blob FROM classifiers WHERE name = ?",
                              (name,)).fetchone()
        if row is not None and row[0] == key:
            return pickle.loads(row[2]), row[1]
        X, y = self.samples()
        clf = make_classifier(name).fit(X, y)
        threshold = calibrate_threshold(name, X, y, target_frr)
        with self._transaction():
            self.db.execute("INSERT INTO classifiers(name, content, threshold, blob) VALUES(?,?,?,?) "
                            "ON CONFLICT(name) DO UPDATE SET content = excluded.content, "
                            "threshold = excluded.threshold, blob = excluded.blob",
                            (name, key, threshold, pickle.dumps(clf)))
        return clf, threshold
