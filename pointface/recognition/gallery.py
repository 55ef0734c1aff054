"""The gallery: enrolled people and their fitted scans in a SQLite database.

A gallery is data that people copy and share, so opening one never executes anything from it:
fits are stored as JSON, the trained identifier as JSON parameters and numpy arrays (read with
allow_pickle=False), and everything read back is validated. The file is marked as pointface's
(`PRAGMA application_id`, `user_version`); a file that is not a pointface gallery is refused
before anything is written to it. A new gallery is built in a temporary file and linked into
place, so two processes creating it at once both end up with the same, complete gallery.

Writes are transactions (a failed enrolment leaves the gallery as it was). Every enrol and
remove bumps a generation counter in the same transaction and clears the cached identifiers;
a cached identifier is used only when its key (generation, classifier, target false-rejection
rate, format version) matches. Reading commands work on galleries the user cannot write (they
then train in memory) and never change the schema: an older gallery gains its new columns on
its first enrol or remove. The gallery records the fitting settings of its first enrolment
(model fingerprint, method, components, band, intrinsics source, identity and the identity
surface's version); fits made otherwise are refused, each mismatch one line.
"""
from __future__ import annotations

import datetime
import io
import json
import math
import os
import sqlite3
from pathlib import Path

import numpy as np

from ..errors import GalleryError

APPLICATION_ID = 0x50744663  # "PtFc"
SCHEMA_VERSION = 3  # 3: scans hold the identity surface (older galleries gain the column)
IDENTIFIER_FORMAT = 4  # bump when the stored identifier's layout changes: old caches retrain
# (4: identity surfaces compared in their own space, `Identifier.space_`)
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
    expression TEXT NOT NULL DEFAULT '[]', quality REAL NOT NULL DEFAULT 1.0,
    camera_source TEXT NOT NULL DEFAULT '',
    surface TEXT NOT NULL DEFAULT '[]',
    UNIQUE (person_id, sha256));
CREATE TABLE IF NOT EXISTS identifiers (
    name TEXT PRIMARY KEY, key TEXT NOT NULL, params TEXT NOT NULL, arrays BLOB NOT NULL);
"""
# The settings a gallery records at its first enrolment and checks every later fit against.
SETTING_KEYS = ("model_path", "model_fingerprint", "method", "components", "band", "intrinsics",
                "model_landmarks", "identity", "surface_version", "expression_fingerprint")
# Added to `scans` after the first layout: (name, declaration); a gallery opened for writing
# gains those it lacks, one opened read-only reads them as empty.
ADDED_COLUMNS = (("expression", "TEXT NOT NULL DEFAULT '[]'"),
                 ("quality", "REAL NOT NULL DEFAULT 1.0"),
                 ("camera_source", "TEXT NOT NULL DEFAULT ''"),
                 ("surface", "TEXT NOT NULL DEFAULT '[]'"))
BUSY_TIMEOUT_S = 30.0
# the columns of `Gallery.to_frame` that every scan has (coefficients and the rest follow)
EXPORT_COLUMNS = ("person", "path", "sha256", "quality", "method", "fitted_at", "rmse_mm",
                  "rotation_x_deg", "rotation_y_deg", "rotation_z_deg")


def default_path() -> Path:
    import platformdirs

    env = os.environ.get("POINTFACE_DB")
    return Path(env) if env else Path(platformdirs.user_data_dir("pointface")) / "gallery.sqlite"


def printable(name: str) -> str:
    """A stored name as it may be printed on one line: control characters (a newline would forge
    a row of `gallery list`) escaped, everything else as given."""
    name = name if isinstance(name, str) else str(name)
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in name)


def check_person_name(person: str) -> None:
    """Refuse a name no one can be enrolled under (GalleryError)."""
    if not isinstance(person, str) or not person.strip():
        raise GalleryError("a person needs a non-empty name")


def _uri(path: Path, mode: str) -> str:
    from urllib.parse import quote

    return f"file:{quote(str(path.resolve()))}?mode={mode}"


def _open_readonly(path: Path):
    """A connection that cannot write. A WAL database in a folder we cannot write cannot even
    be read normally (SQLite wants its -shm file): then the file is read as it is on disk."""
    db = sqlite3.connect(_uri(path, "ro"), uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None)
    try:
        db.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        return db
    except sqlite3.OperationalError as exc:
        db.close()
        if "locked" in str(exc) or "busy" in str(exc):
            raise  # another process is writing: wait for it, never read past its journal
        return sqlite3.connect(_uri(path, "ro") + "&immutable=1", uri=True, isolation_level=None)


def _inspect(path: Path) -> str:
    """What the existing file at `path` is, read without writing: "pointface", "legacy" (a
    pointface 0.1 gallery), "empty" (a database without tables) or the reason it is none."""
    try:
        db = _open_readonly(path)
        try:
            app, = db.execute("PRAGMA application_id").fetchone()
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if app == APPLICATION_ID:
                return "pointface"
            if app != 0:
                return f"another application's database (application_id {app:#x})"
            if not tables:
                return "empty"
            if {"meta", "people", "scans"} <= tables:
                row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                if row is not None and row[0] == "1":
                    return "legacy"
            return f"a database with other tables ({', '.join(sorted(tables)[:4])})"
        finally:
            db.close()
    except sqlite3.DatabaseError as exc:
        return f"not an SQLite database ({exc})"


class Gallery:
    """A gallery database at `path`.

    create : make the gallery when there is none (reading commands pass False)
    readonly : open without ever writing (identification against a gallery one cannot write)
    """

    def __init__(self, path, *, create: bool = True, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        if self.path.exists() and not self.path.is_file():
            raise GalleryError(f"{self.path}: not a regular file")
        if not self.path.exists():
            if not create or readonly:
                raise GalleryError(f"{self.path}: no gallery here yet (enrol someone first)")
            self._create()
        kind = _inspect(self.path)
        if kind == "empty" and self.path.stat().st_size == 0 and create and not readonly:
            kind = "new"
        if kind not in ("pointface", "legacy", "new"):
            raise GalleryError(f"{self.path}: not a pointface gallery ({kind}); nothing was written to it")
        if not readonly and not (os.access(self.path, os.W_OK) and os.access(self.path.parent, os.W_OK)):
            # SQLite would open it anyway and fail at the first write with a less helpful message
            where = "file" if not os.access(self.path, os.W_OK) else "folder"
            raise GalleryError(f"{self.path}: the gallery is read-only here (its {where} cannot be "
                               "written); identify and gallery list, show and export can still read it")
        try:
            self.db = self._connect()
            if kind == "new":
                self._initialise()
            elif kind == "legacy" and not readonly:
                self._migrate_legacy()
            self._legacy = kind == "legacy" and readonly
            version = self._user_version()
            self._columns = {r[1] for r in self.db.execute("PRAGMA table_info(scans)")}
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: not a usable pointface gallery ({exc})") from None
        if version > SCHEMA_VERSION:
            raise GalleryError(f"{self.path}: gallery schema {version} is newer than this pointface "
                               f"({SCHEMA_VERSION}); upgrade pointface")

    # ---- opening and creating ------------------------------------------------------------
    def _connect(self):
        if self.readonly:
            return _open_readonly(self.path)
        db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        db.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        db.execute("PRAGMA foreign_keys = ON")
        return db

    def _create(self):
        """Build the empty gallery in a temporary file beside `path` and link it into place: a
        concurrent creator either wins (and we open its gallery) or loses to us, never half."""
        import tempfile

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".new", dir=self.path.parent)
            os.close(fd)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # as a plain new file would be, not mkstemp's 0600
        except OSError as exc:
            raise GalleryError(f"{self.path}: cannot create the gallery ({exc.strerror})") from None
        try:
            db = sqlite3.connect(tmp, isolation_level=None)
            try:
                self.db = db
                self._initialise()
                db.execute("PRAGMA journal_mode = WAL")  # lasts in the file: concurrent readers
            finally:
                db.close()
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                pass  # another process created it first: open theirs
            except OSError:  # a file system without hard links
                if not self.path.exists():
                    os.replace(tmp, self.path)
        except (OSError, sqlite3.DatabaseError) as exc:
            raise GalleryError(f"{self.path}: cannot create the gallery ({exc})") from None
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    def _initialise(self):
        with self._transaction():
            for statement in SCHEMA.split(";"):  # one at a time: executescript() commits
                if statement.strip():
                    self.db.execute(statement)
            self._set_meta("schema_version", str(SCHEMA_VERSION))
            self._set_meta("generation", "0")
            self.db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            self.db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    def _migrate_legacy(self):
        """A pointface 0.1 gallery: its cached classifiers were pickles and are dropped unread;
        the fits stay."""
        with self._transaction():
            self.db.execute("DROP TABLE IF EXISTS classifiers")
            self._add_columns()
            for statement in SCHEMA.split(";"):
                if statement.strip():
                    self.db.execute(statement)
            self._set_meta("schema_version", str(SCHEMA_VERSION))
            if self.meta("generation") is None:
                self._set_meta("generation", "0")
            self.db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            self.db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    def _add_columns(self):
        columns = {r[1] for r in self.db.execute("PRAGMA table_info(scans)")}
        for name, spec in ADDED_COLUMNS:
            if name not in columns:
                self.db.execute(f"ALTER TABLE scans ADD COLUMN {name} {spec}")

    def _upgrade(self):
        """Before the first change of an older pointface gallery (never on reading, so that the
        pointface that made it can still read it): the columns it lacks (its fits keep their
        values; a scan without an identity surface has '[]')."""
        if self._user_version() >= SCHEMA_VERSION:
            return
        try:
            with self._transaction():
                self._add_columns()
                self._set_meta("schema_version", str(SCHEMA_VERSION))
                self.db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: could not write the gallery ({exc})") from None
        self._columns = {r[1] for r in self.db.execute("PRAGMA table_info(scans)")}

    def _user_version(self) -> int:
        if getattr(self, "_legacy", False):
            return 1
        return int(self.db.execute("PRAGMA user_version").fetchone()[0])

    def close(self):
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()

    def _transaction(self):
        db, readonly, path = self.db, self.readonly, self.path

        class _Tx:
            def __enter__(self):
                if readonly:
                    raise GalleryError(f"{path}: opened read-only")
                db.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, *_):
                db.execute("ROLLBACK" if exc_type else "COMMIT")
                return False

        return _Tx()

    # ---- meta -----------------------------------------------------------------------------
    def meta(self, key):
        row = self._read("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def _read(self, query, parameters=()):
        """A query of a reading method; a damaged file is a GalleryError, not a traceback."""
        try:
            return self.db.execute(query, parameters)
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: corrupt gallery ({exc})") from None

    def _set_meta(self, key, value):
        self.db.execute("INSERT INTO meta(key, value) VALUES(?, ?) ON CONFLICT(key) DO UPDATE "
                        "SET value = excluded.value", (key, str(value)))

    def generation(self) -> int:
        """A counter bumped by every change of the enrolled scans (never reused)."""
        raw = self.meta("generation")
        try:
            return int(raw or 0)
        except ValueError:
            raise GalleryError(f"{self.path}: corrupt gallery (generation {raw!r})") from None

    def settings(self) -> dict:
        """The fitting settings the gallery was built with (empty for a new gallery)."""
        raw = self.meta("settings")
        if not raw:
            return {}
        try:
            settings = json.loads(raw)
        except ValueError:
            settings = None
        if not isinstance(settings, dict) or not {"model_path", "model_fingerprint"} <= set(settings):
            raise GalleryError(f"{self.path}: corrupt gallery (its settings are not readable)")
        return settings

    def check_settings(self, settings: dict):
        """GalleryError (one line) unless fits made with `settings` compare with the stored ones."""
        stored = self.settings()
        enrolled = bool(stored) or self._read("SELECT 1 FROM scans LIMIT 1").fetchone() is not None
        if enrolled and settings.get("identity") and settings["identity"] != self.identity():
            # also for galleries whose settings predate the identity (they compare coefficients)
            raise GalleryError(f"{self.path}: the gallery compares identity {self.identity()}, not "
                               f"{settings['identity']}; leave --identity out to use the gallery's")
        if not stored:
            return
        if stored["model_fingerprint"] != settings.get("model_fingerprint"):
            hint = (" (galleries made before pointface 0.2 with the default model: --model procedural)"
                    if stored["model_path"] == "default" else "")
            raise GalleryError(f"{self.path}: the gallery was fitted with model {stored['model_path']} "
                               f"({stored['model_fingerprint']}), not {settings.get('model_path')} "
                               f"({settings.get('model_fingerprint')}); pass --model "
                               f"{stored['model_path']}{hint}")
        if "surface_version" in settings:
            self._check_surface_version(settings["surface_version"])
        for key, option in (("method", "--method"), ("components", "--components"),
                            ("band", "--band/--near/--far"), ("intrinsics", "--intrinsics"),
                            ("model_landmarks", "--model-landmarks")):
            if key in stored and key in settings and not _same_setting(stored[key], settings[key]):
                raise GalleryError(f"{self.path}: the gallery's fits were made with {key} "
                                   f"{stored[key]}, not {settings[key]}; leave {option} out to use "
                                   f"the gallery's")
        # recorded since session 18 (None in galleries, and settings of library callers, made
        # without it): the shape fingerprint above does not see a model's expressions
        expressions = stored.get("expression_fingerprint"), settings.get("expression_fingerprint")
        if None not in expressions and expressions[0] != expressions[1]:
            raise GalleryError(f"{self.path}: the gallery's fits were made with a model whose "
                               f"expressions differ from {settings.get('model_path')}'s (fingerprints "
                               f"{expressions[0]} and {expressions[1]}): use the gallery's model, "
                               f"{stored['model_path']}")

    # ---- writing --------------------------------------------------------------------------
    def enrol(self, person: str, fits: list, settings: dict) -> tuple[int, list]:
        """Store fits under `person`, all or nothing. `fits` is a list of (path, file sha256,
        FitResult); a file already stored for this person is skipped. Returns (added, duplicates).
        Every fit must be ok and made with the gallery's settings, and no file may be stored
        for another person already (GalleryError otherwise)."""
        from ..dataset import quality_weight

        check_person_name(person)
        if settings.get("identity", "surface") == "surface" and "surface_version" not in settings:
            from ..fitting.identity_surface import SURFACE_VERSION

            settings = {**settings, "surface_version": SURFACE_VERSION}  # what this pointface measures
        self._upgrade()
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        added, duplicates = 0, []
        try:
            with self._transaction():
                # inside the transaction, where no other writer can come between: two first
                # enrolments with different settings must not both be stored
                self.check_settings(settings)
                for path, sha, result in fits:
                    problem = _unfit_reason(result, settings)
                    holders = self.people_with_scan(sha)
                    others = [] if person in holders else holders  # stored already: a duplicate
                    if others:  # one frame standing for two people would make them look alike
                        problem = f"the same file is enrolled for {', '.join(map(printable, others))}"
                    if problem:
                        raise GalleryError(f"{path}: not enrolled: {problem}")
                if not self.settings():
                    self._set_meta("settings", json.dumps({k: settings.get(k) for k in SETTING_KEYS}))
                self.db.execute("INSERT OR IGNORE INTO people(name, created) VALUES(?, ?)", (person, now))
                pid = self.db.execute("SELECT id FROM people WHERE name = ?", (person,)).fetchone()[0]
                for path, sha, result in fits:
                    cur = self.db.execute(
                        "INSERT OR IGNORE INTO scans(person_id, path, sha256, coefficients, pose, "
                        "metrics, method, model_fingerprint, fitted_at, expression, quality, "
                        "camera_source, surface) VALUES(?,?,?,?,?,?,?,?,?,?,?,?,?)",
                        (pid, str(path), sha, json.dumps(list(map(float, result.shape_coefficients))),
                         json.dumps(result.pose.to_dict()), result_json(result.metrics),
                         result.method, result.model_fingerprint, now,
                         json.dumps(list(map(float, result.expression_coefficients))),
                         quality_weight(result), result.camera.get("source", ""),
                         json.dumps(list(map(float, result.identity_surface)))))
                    if cur.rowcount:
                        added += 1
                    else:
                        duplicates.append(str(path))
                if not self.db.execute("SELECT 1 FROM scans WHERE person_id = ?", (pid,)).fetchone():
                    self.db.execute("DELETE FROM people WHERE id = ?", (pid,))
                if added:
                    self._changed()
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: could not write the gallery ({exc})") from None
        return added, duplicates

    def _changed(self):
        """Inside the transaction of a change: a new generation, and no stale identifier."""
        self._set_meta("generation", str(self.generation() + 1))
        self.db.execute("DELETE FROM identifiers")

    def has_scan(self, person: str, sha: str) -> bool:
        return self._read("SELECT 1 FROM scans JOIN people ON people.id = person_id "
                          "WHERE name = ? AND sha256 = ?", (person, sha)).fetchone() is not None

    def people_with_scan(self, sha: str) -> list[str]:
        """The people a file (by its sha256) is enrolled for."""
        return [r[0] for r in self._read("SELECT DISTINCT name FROM scans JOIN people ON "
                                         "people.id = person_id WHERE sha256 = ? ORDER BY name",
                                         (sha,)).fetchall()]

    def remove(self, person: str) -> int:
        self._upgrade()
        try:
            with self._transaction():
                row = self.db.execute("SELECT id FROM people WHERE name = ?", (person,)).fetchone()
                if row is None:
                    raise GalleryError(f"{self.path}: no person {printable(person)!r} in the gallery")
                n = self.db.execute("DELETE FROM scans WHERE person_id = ?", (row[0],)).rowcount
                self.db.execute("DELETE FROM people WHERE id = ?", (row[0],))
                self._changed()
        except sqlite3.DatabaseError as exc:
            raise GalleryError(f"{self.path}: could not write the gallery ({exc})") from None
        return n

    # ---- reading --------------------------------------------------------------------------
    def people(self) -> list[tuple[str, int]]:
        return [(str(name), n) for name, n in self._read(
            "SELECT name, COUNT(scans.id) FROM people LEFT JOIN scans ON "
            "scans.person_id = people.id GROUP BY people.id ORDER BY name").fetchall()]

    def scans(self, person: str | None = None) -> list[dict]:
        added = [name for name, _ in ADDED_COLUMNS if name in self._columns]
        query = ("SELECT name, path, sha256, coefficients, pose, metrics, method, fitted_at"
                 f"{''.join(', ' + name for name in added)} FROM scans JOIN people ON "
                 "people.id = person_id")
        rows = self._read(query + (" WHERE name = ?" if person else "") + " ORDER BY name, scans.id",
                          (person,) if person else ()).fetchall()
        if person and not rows:
            raise GalleryError(f"{self.path}: no person {printable(person)!r} in the gallery")
        out = []
        for r in rows:
            where = f"{self.path}: corrupt gallery (scan {printable(r[1])!r} of {printable(r[0])!r}:"
            pose = _json_dict(r[4], f"{where} pose)")
            rotation = pose.get("rotation_deg", [0.0, 0.0, 0.0])
            if not (isinstance(rotation, list) and len(rotation) == 3
                    and all(isinstance(a, (int, float)) for a in rotation)):
                raise GalleryError(f"{where} pose) has no rotation of three numbers")
            metrics = _json_dict(r[5], f"{where} metrics)")
            metrics = {k: v for k, v in metrics.items() if isinstance(v, (int, float, type(None)))}
            more = dict(zip(added, r[8:]))
            out.append({"person": str(r[0]), "path": str(r[1]), "sha256": str(r[2]),
                        "coefficients": _numbers(r[3], f"{where} coefficients)"),
                        "pose": pose, "metrics": metrics, "method": str(r[6]),
                        "fitted_at": r[7],
                        "expression": _numbers(more.get("expression", "[]"), f"{where} expression)"),
                        "quality": _quality(more.get("quality", 1.0), f"{where} quality)"),
                        "camera_source": str(more.get("camera_source", "")),
                        "surface": _numbers(more.get("surface", "[]"), f"{where} surface)")})
        return out

    def identity(self) -> str:
        """What the gallery compares ("surface" or "coefficients"; recognition/identity.py):
        as recorded at its first enrolment; galleries from before the identity surface compare
        coefficients."""
        from .identity import DEFAULT_IDENTITY, IDENTITIES

        settings = self.settings()
        if not settings and self._read("SELECT 1 FROM scans LIMIT 1").fetchone() is None:
            return DEFAULT_IDENTITY  # nothing enrolled yet
        identity = settings.get("identity") or "coefficients"
        if identity not in IDENTITIES:
            raise GalleryError(f"{self.path}: corrupt gallery (identity {printable(str(identity))!r})")
        return identity

    def to_frame(self):
        """Every enrolled scan as a pandas DataFrame: person, path, quality, method, fitted_at,
        RMSE, rotation, coefficients a1..aN, expression e1..eM and identity surface s1..sC."""
        import pandas as pd

        rows = [{"person": r["person"], "path": r["path"], "sha256": r["sha256"],
                 "quality": r["quality"], "method": r["method"], "fitted_at": r["fitted_at"],
                 "rmse_mm": r["metrics"].get("rmse_mm"),
                 **{f"rotation_{a}_deg": v for a, v in zip("xyz", r["pose"].get("rotation_deg", ()))},
                 **{f"a{i + 1}": c for i, c in enumerate(r["coefficients"])},
                 **{f"e{i + 1}": c for i, c in enumerate(r["expression"])},
                 **{f"s{i + 1}": h for i, h in enumerate(r["surface"])}}
                for r in self.scans()]
        # an empty gallery is still a table a script can read: its fixed columns
        return pd.DataFrame(rows, columns=None if rows else EXPORT_COLUMNS)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Identity vectors X (n, k) (the gallery's `identity`), person names y (n,) and quality
        weights w (n,) of every enrolled scan."""
        rows = self.scans()
        if not rows:
            raise GalleryError(f"{self.path}: the gallery is empty; enrol people first")
        key = "surface" if self.identity() == "surface" else "coefficients"
        lengths = {len(r[key]) for r in rows}
        if len(lengths) != 1 or 0 in lengths:
            raise GalleryError(f"{self.path}: corrupt gallery (scans with {sorted(lengths)} "
                               f"{'identity surface cells' if key == 'surface' else 'coefficients'})")
        return (np.array([r[key] for r in rows], float), np.array([r["person"] for r in rows]),
                np.array([r["quality"] for r in rows], float))

    # ---- the trained identifier, cached as plain data -------------------------------------------
    def identifier(self, classifier: str, target_frr: float, model=None):
        """The open-set Identifier for the current content, trained and calibrated when the cache
        does not hold one for exactly this content (and stored, unless read-only). Training a
        gallery of identity surfaces needs its model (for the population covariance of the
        gate and the space surfaces are compared in): `model`, else the gallery's own model file,
        loaded and checked by fingerprint. Surfaces of another version are refused."""
        import sklearn

        from .. import __version__
        from ..fitting.identity_surface import SURFACE_VERSION
        from .openset import Identifier

        surfaces = self.identity() == "surface"
        if surfaces:
            self._check_surface_version(SURFACE_VERSION)
        key = json.dumps([self.generation(), classifier, float(target_frr), IDENTIFIER_FORMAT,
                          __version__, sklearn.__version__])
        if not self._legacy:
            row = self.db.execute("SELECT key, params, arrays FROM identifiers WHERE name = ?",
                                  (classifier,)).fetchone()
            if row is not None and row[0] == key:
                try:
                    with np.load(io.BytesIO(row[2]), allow_pickle=False) as npz:
                        arrays = {name: npz[name] for name in npz.files}
                    cached = Identifier.from_state(json.loads(row[1]), arrays)
                    # surfaces are compared in their space, coefficients in all of theirs
                    if (cached.space_ is not None) == surfaces:
                        return cached
                except Exception:  # noqa: BLE001 - whatever is wrong with it, retraining is safe
                    pass  # a damaged cache is retrained, never a dead end
        X, y, w = self.samples()
        population, space = self._population(X.shape[1], model)
        identifier = Identifier(classifier, target_frr, population, space).fit(X, y, sample_weight=w)
        if not self.readonly:
            params, arrays = identifier.get_state()
            buffer = io.BytesIO()
            np.savez(buffer, **arrays)
            try:
                with self._transaction():
                    self.db.execute("INSERT INTO identifiers(name, key, params, arrays) VALUES(?,?,?,?) "
                                    "ON CONFLICT(name) DO UPDATE SET key = excluded.key, "
                                    "params = excluded.params, arrays = excluded.arrays",
                                    (classifier, key, json.dumps(params), buffer.getvalue()))
            except sqlite3.DatabaseError:
                pass  # could not cache (e.g. the file is read-only): the identifier still works
        return identifier


    def _check_surface_version(self, version: int):
        """GalleryError unless the gallery's identity surfaces are of `version` (a gallery of
        surfaces that recorded none holds version 1)."""
        from ..fitting.identity_surface import recorded_version

        stored = self.settings()
        if self.identity() != "surface" or not stored:
            return
        held = recorded_version(stored.get("surface_version"))
        if held != version:
            raise GalleryError(f"{self.path}: the gallery holds identity surfaces of version {held}, "
                               f"this pointface measures version {version}: enrol the people again "
                               f"into a new gallery (`pointface gallery show PERSON` lists their scans)")

    def _population(self, k: int, model):
        """The gate's population covariance and the identities' space (identity.py); the
        surfaces' version is checked by `identifier`, the one caller."""
        from .identity import population

        identity = self.identity()
        if identity == "surface" and model is None:
            from ..errors import PointfaceError
            from ..models import load_model

            settings = self.settings()
            try:
                model = load_model(settings["model_path"])
            except PointfaceError as exc:
                raise GalleryError(f"{self.path}: cannot train its identifier without its model "
                                   f"({exc})") from None
            if model.fingerprint != settings.get("model_fingerprint"):
                raise GalleryError(f"{self.path}: {settings['model_path']} is not the model the "
                                   "gallery was fitted with (its fingerprint differs)")
        try:
            return population(identity, k, model)
        except ValueError as exc:
            raise GalleryError(f"{self.path}: {exc}") from None


def result_json(value) -> str:
    """Strict JSON of a fit's metrics (NaN becomes null)."""
    from ..fitting.result import finite

    return json.dumps(finite(value), allow_nan=False)


def _unfit_reason(result, settings) -> str | None:
    """Why a FitResult cannot join a gallery with `settings`, or None."""
    if not result.ok:
        return f"the fit is not ok ({result.status})"
    from ..fitting.quality import enrolment_refusal

    noisy = enrolment_refusal(result)
    if noisy:
        return noisy
    if result.model_fingerprint != settings.get("model_fingerprint"):
        return "fitted with another model"
    if settings.get("components") is not None and len(result.shape_coefficients) != settings["components"]:
        return (f"{len(result.shape_coefficients)} coefficients, the gallery has "
                f"{settings['components']}")
    if not all(math.isfinite(a) for a in result.shape_coefficients):
        return "coefficients that are not finite"
    if settings.get("identity") != "surface" and not result.shape_coefficients:
        return "no shape coefficients to compare (fitted with 0 components)"
    if settings.get("identity") == "surface":
        if not result.identity_surface:
            return "no identity surface (a fit made before pointface measured it)"
        if not all(math.isfinite(h) for h in result.identity_surface):
            return "an identity surface that is not finite"
        if settings.get("surface_version") not in (None, result.identity_surface_version):
            return (f"an identity surface of version {result.identity_surface_version}, the "
                    f"gallery's are version {settings['surface_version']} (fit the scan again)")
    return None


def _numbers(raw, where) -> list:
    try:
        values = json.loads(raw)
        if isinstance(values, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                            and math.isfinite(v) for v in values):
            return [float(v) for v in values]
    except (TypeError, ValueError):
        pass
    raise GalleryError(f"{where} not a list of numbers")


def _json_dict(raw, where) -> dict:
    try:
        value = json.loads(raw)
        if isinstance(value, dict):
            return value
    except (TypeError, ValueError):
        pass
    raise GalleryError(f"{where} not a JSON object")


def _quality(raw, where) -> float:
    if isinstance(raw, (int, float)) and math.isfinite(raw) and 0 < raw <= 1:
        return float(raw)
    raise GalleryError(f"{where} not a weight in (0, 1]")


def _same_setting(stored, given) -> bool:
    """Equal, or two names of one file (galleries record files by absolute path; older ones as
    typed, relative to where they were made)."""
    if stored == given:
        return True
    try:
        return isinstance(stored, str) and isinstance(given, str) and os.path.samefile(stored, given)
    except OSError:
        return False
