"""Many scans into one table: `pointface fit data/**/*.png --table fits.parquet`.

Each finished fit is appended at once to a journal beside the table (`.NAME.journal.jsonl`, one
JSON object per line, flushed per row), so a failing scan or a killed run loses no finished row;
at the end the table (CSV, or Parquet when pyarrow is installed) is written atomically from the
journal in the order the scans were given, and the journal removed. `resume` keeps the rows of
an existing table and journal and fits only the scans without a row (scans that could not be
read are tried again). Rows are the fit-table rows of dataset.py.
"""
from __future__ import annotations

import glob
import json
import os
from pathlib import Path

from .dataset import read_fit_table, write_fit_table
from .errors import InputError

TABLE_SUFFIXES = (".csv", ".parquet")


def expand_scans(items) -> list[Path]:
    """Files as given; folders searched recursively for scans; patterns (`*`, `?`, `[`, `**`)
    expanded here too, for shells that pass them unexpanded. A name that matches nothing is kept
    (it becomes a row saying the file was not found)."""
    from .dataset import SCAN_SUFFIXES

    suffixes = SCAN_SUFFIXES + (".mat", ".pcd", ".ply")
    out = []
    for item in map(str, items):
        path = Path(item)
        if os.path.isdir(path):  # os.path: False on any OSError (a name too long, ...)
            out.extend(sorted(p for p in path.rglob("*") if p.suffix.lower() in suffixes and p.is_file()))
        elif not os.path.exists(path) and any(c in item for c in "*?["):
            out.extend(sorted(Path(p) for p in glob.glob(item, recursive=True)))
        else:
            out.append(path)
    seen, unique = set(), []
    for p in out:
        if str(p) not in seen:
            seen.add(str(p))
            unique.append(p)
    return unique


def journal_path(table: Path) -> Path:
    return table.with_name(f".{table.name}.journal.jsonl")


def read_rows(table: Path) -> list[dict]:
    """The rows of an existing table and of its journal (a torn last journal line is dropped)."""
    rows = []
    if table.exists():
        frame = read_fit_table(table)
        rows.extend(frame.to_dict("records"))
    return rows + journal_rows(table)


def journal_rows(table: Path) -> list[dict]:
    """The rows of the table's journal, if any (a torn or unreadable line is dropped)."""
    journal = journal_path(table)
    if not journal.exists():
        return []
    rows = []
    for line in journal.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # the line a killed run was writing
        if isinstance(row, dict) and isinstance(row.get("scan"), str):
            rows.append(row)
    return rows


def _current(row: dict) -> bool:
    """Whether a resumed row is as this pointface would fit it: an ok row's identity surface of
    another version (before the version was recorded: 1) is fitted again."""
    from .fitting.identity_surface import SURFACE_VERSION, recorded_version

    if row.get("status") != "ok" or "s1" not in row:
        return True
    return recorded_version(row.get("surface_version")) == SURFACE_VERSION


def resume_mismatch(rows: list[dict], options, model,
                    keys=("method", "components", "model")) -> str | None:
    """What differs between the fits a table's rows hold and this run's method, component
    count and model (by fingerprint; only those of `keys`), said in one phrase; None when
    nothing does. A resumed table whose rows were fitted otherwise would mix fits that do not
    compare."""
    fitted = [r for r in rows if isinstance(r.get("method"), str)]  # rows that say how
    wanted = {"method": options.method, "model": model.fingerprint,
              "components": min(options.components, model.n_components)}
    found = {"method": {r.get("method") for r in fitted},
             "model": {r.get("model_fingerprint") for r in fitted},
             "components": {sum(1 for k, v in r.items() if k[:1] == "a" and k[1:].isdigit()
                                and v is not None and v == v) for r in fitted if r.get("status") == "ok"}}
    was, now = [], []
    for key, values in found.items():
        if key not in keys:
            continue
        values = {str(v) if key == "model" else v for v in values if v is not None and v == v}
        if values - {wanted[key]}:
            was.append(f"{key} {' and '.join(map(str, sorted(values, key=str)))}")
            now.append(f"{key} {wanted[key]}")
    if not was:
        return None
    return f"its rows were fitted with {', '.join(was)}, this run asks for {', '.join(now)}"


def run_settings(preprocessing, intrinsics_spec, options) -> str:
    """What a table row records of how its scan was prepared and fitted beyond method,
    components and model (the `fit_settings` column, JSON): band, ROI, median filter, depth
    scale, the intrinsics option and whether expression was fitted."""
    from dataclasses import asdict

    return json.dumps({**asdict(preprocessing), "intrinsics": intrinsics_spec or "auto",
                       "expression": options.expression}, sort_keys=True)


def settings_mismatch(rows: list[dict], settings: str) -> str | None:
    """How the `fit_settings` of a table's rows differ from this run's, in one phrase (rows of
    tables written before the column: not compared); None when they do not."""
    wanted = json.loads(settings)
    differing = {}
    for row in rows:
        recorded = row.get("fit_settings")
        if not isinstance(recorded, str):
            continue
        try:
            recorded = json.loads(recorded)
        except ValueError:
            continue
        for key, value in recorded.items():
            if key in wanted and value != wanted[key]:
                differing.setdefault(key, value)
    if not differing:
        return None
    was = ", ".join(f"{k} {json.dumps(v)}" for k, v in sorted(differing.items()))
    now = ", ".join(f"{k} {json.dumps(wanted[k])}" for k in sorted(differing))
    return f"its rows were prepared with {was}, this run asks for {now}"


def check_table_path(path: Path) -> None:
    if path.suffix.lower() not in TABLE_SUFFIXES:
        raise InputError(f"{path}: a table is .csv or .parquet")
    if path.suffix.lower() == ".parquet":
        import importlib.util

        if importlib.util.find_spec("pyarrow") is None:
            raise InputError(f"{path}: writing Parquet needs pyarrow (pip install 'pointface[parquet]')") from None
    folder = path.resolve().parent
    if not folder.is_dir():
        raise InputError(f"{path}: the folder to write into does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{path}: the folder to write into is not writable")
    if path.exists() and (not path.is_file() or path.stat().st_size):
        # a file of the user's own (a spreadsheet, another tool's output) is never replaced
        from .dataset import read_fit_table

        try:
            read_fit_table(path)
        except InputError as exc:
            raise InputError(f"{exc}; left as it is: choose another --table") from None


def fit_to_table(paths, table, model_path="default", options=None, *, intrinsics_spec=None,
                 preprocessing=None, workers: int = 1, scheduler: str | None = None,
                 resume: bool = False, person_from_folder: bool = False, on_done=None):
    """Fit every scan of `paths` into the table at `table`; returns the DataFrame written.

    person_from_folder : the `person` column is each scan's parent folder name
    on_done : called once per fitted (or failed) scan, e.g. a progress bar's update
    """
    import pandas as pd

    from .dataset import fit_row, scan_sha256
    from .depth import Preprocessing
    from .fitting import FitOptions
    from .pipeline import checked_model, fit_many

    table = Path(table)
    check_table_path(table)
    paths = [Path(p) for p in paths]
    options = (options or FitOptions()).resolved()
    model = checked_model(model_path)  # before the journal: a refused model leaves no file
    if scheduler is not None:
        from .pipeline import check_scheduler

        check_scheduler(scheduler)  # a mistyped address leaves no journal either
    journal = _locked_journal(table)
    try:
        previous = read_rows(table) if resume else []
        settings = run_settings(preprocessing or Preprocessing(), intrinsics_spec, options)
        if previous:
            mismatch = resume_mismatch(previous, options, model) or settings_mismatch(previous, settings)
            if mismatch:
                raise InputError(f"{table}: {mismatch}: resume with the settings it was made "
                                 f"with, or write another table")
        if not resume:
            left = len(journal_rows(table))
            if left:  # an interrupted run's finished fits: never dropped unasked
                raise InputError(f"{table}: an interrupted run left {left} finished fit(s) in "
                                 f"{journal_path(table)}: --resume keeps them; delete that file "
                                 "to start afresh")
        # Rows are matched by the file they name (a scan typed as people/a.png or as its full
        # path is one scan); a relative name resolves against the current directory.
        finished = {scan_key(r["scan"]): r for r in previous if r.get("status") != "error"}
        todo = [p for p in paths if scan_key(p) not in finished or not _current(finished[scan_key(p)])]
        with open(journal.name, "rb") as f:  # a killed run may have left half a line: end it first
            f.seek(0, os.SEEK_END)
            torn = False
            if f.tell():
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
        if torn:
            journal.write("\n")
    except BaseException:
        _release(journal, table)
        raise

    def record(item):
        path, result, error = item
        person = Path(path).parent.name if person_from_folder else None
        row = {**fit_row(result, person=person, error=error, scan=str(path)), "sha256": scan_sha256(path),
               "fit_settings": settings}
        journal.write(json.dumps(_plain(row), allow_nan=False) + "\n")
        journal.flush()
        os.fsync(journal.fileno())
        finished[scan_key(path)] = row
        if on_done:
            on_done(row)

    try:
        fit_many(todo, model_path, options, intrinsics_spec=intrinsics_spec,
                 preprocessing=preprocessing or Preprocessing(), workers=workers, scheduler=scheduler,
                 on_done=record)
        order = {scan_key(p): i for i, p in enumerate(paths)}
        rows = sorted(finished.values(), key=lambda r: order.get(scan_key(r["scan"]), len(order)))
        if rows and all(r.get("status") == "error" for r in rows) and not table.exists():
            # bad input only: no table (as one unreadable scan writes no JSON)
            _remove_own(journal)
            raise InputError(f"{table}: not written: none of the {len(rows)} scans could be read "
                             f"(the first: {rows[0]['reasons']})")
        frame = pd.DataFrame(rows)
        write_fit_table(frame, table)
        _remove_own(journal)
        return frame
    finally:
        _release(journal, table)


def scan_key(path) -> str:
    """The key of a scan's row: its absolute, resolved path."""
    return os.path.realpath(str(path))


def _locked_journal(table: Path):
    """The table's journal, opened for appending and locked for this run: a second run on the
    same table is refused while one writes it (each would drop the other's rows)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock to take
        fcntl = None
    for _ in range(3):
        try:
            journal = open(journal_path(table), "a", encoding="utf-8")
        except OSError as exc:
            raise InputError(f"{journal_path(table)}: cannot write the journal ({exc.strerror})") from None
        if fcntl is None:
            break
        try:
            fcntl.flock(journal.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            journal.close()
            raise InputError(f"{table}: another pointface run is writing this table (its journal "
                             f"{journal_path(table)} is locked); wait for it or choose another "
                             "--table") from None
        if _still_named(journal):
            break
        journal.close()  # the run before us finished and removed the file we opened: open anew
    else:
        raise InputError(f"{table}: other pointface runs keep replacing its journal "
                         f"{journal_path(table)}; wait for them or choose another --table")
    return journal


def _still_named(journal) -> bool:
    """Whether the journal's path still names the file this run holds open (and locked)."""
    try:
        return os.stat(journal.name).st_ino == os.fstat(journal.fileno()).st_ino
    except FileNotFoundError:
        return False


def _remove_own(journal) -> None:
    """Remove the journal this run holds locked, and never a file another run has put at its
    path since (only the holder of the lock removes it, so one run's journal cannot be another's)."""
    if _still_named(journal):
        os.unlink(journal.name)


def _release(journal, table: Path) -> None:
    """Close (and so unlock) the journal; left empty (nothing was fitted into it), it is removed."""
    try:
        journal.flush()
        if os.fstat(journal.fileno()).st_size == 0:
            _remove_own(journal)
    finally:
        journal.close()


def _plain(row: dict) -> dict:
    """JSON-ready values (NaN -> None, numpy scalars -> Python)."""
    from .fitting.result import finite

    return finite(row)
