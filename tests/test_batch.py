"""Many scans into one table: folders and patterns, a row per scan, resume after a kill, Dask."""
import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from pointface.batch import journal_path
from pointface.cli import cli


@pytest.fixture(scope="module")
def people(tmp_path_factory):
    root = tmp_path_factory.mktemp("people")
    runner = CliRunner()
    for person, seeds in (("alice", (1, 2)), ("bob", (3,))):
        (root / person).mkdir()
        for seed in seeds:
            runner.invoke(cli, ["synth", str(root / person / f"{seed}.png"), "--seed", str(seed)])
    (root / "bob" / "broken.png").write_bytes(b"not a png")
    return root


def test_a_folder_into_a_table_with_a_row_per_scan(people, tmp_path):
    table = tmp_path / "fits.csv"
    out = CliRunner().invoke(cli, ["fit", str(people), "--table", str(table), "--person-from-folder"])
    assert out.exit_code == 0, out.output
    assert "fitted 3 of 4 scans (0 without a plausible face, 1 unreadable)" in out.output
    frame = pd.read_csv(table)
    assert list(frame.person) == ["alice", "alice", "bob", "bob"]
    assert list(frame.status) == ["ok", "ok", "ok", "error"]
    assert "not a readable image" in frame.reasons[3]
    assert {"a1", "a20", "rotation_y_deg", "fit_s", "camera_source"} <= set(frame.columns)
    assert frame.enrollable.dtype == bool and list(frame.enrollable) == [True, True, True, False]
    assert not journal_path(table).exists()


def test_resume_keeps_finished_rows_and_fits_the_rest(people, tmp_path):
    table = tmp_path / "fits.csv"
    first = str(people / "alice" / "1.png")
    # what a run killed after its first scan leaves: one journal row and a torn line
    sentinel = {"scan": first, "person": "alice", "status": "ok", "quality": 0.123, "a1": 9.0}
    journal_path(table).write_text(json.dumps(sentinel) + "\n" + '{"scan": "half a li')
    out = CliRunner().invoke(cli, ["fit", f"{people}/**/*.png", "--table", str(table), "--resume"])
    assert out.exit_code == 0, out.output
    frame = pd.read_csv(table).set_index("scan")
    assert frame.loc[first, "quality"] == 0.123  # not fitted again
    assert len(frame) == 4 and (frame.status == "ok").sum() == 3


def test_resume_refits_rows_of_an_older_identity_surface(people, tmp_path):
    """A row whose identity surface is of another version (none recorded: version 1) is fitted
    again, so that a resumed table never mixes surfaces that do not compare."""
    from pointface.fitting.identity_surface import SURFACE_VERSION

    table = tmp_path / "fits.csv"
    first = str(people / "alice" / "1.png")
    old = {"scan": first, "person": "alice", "status": "ok", "quality": 0.123, "a1": 9.0, "s1": 1.0}
    other = {**old, "scan": "elsewhere.png"}  # not in this run: kept as it is
    journal_path(table).write_text(json.dumps(old) + "\n" + json.dumps(other) + "\n")
    out = CliRunner().invoke(cli, ["fit", first, "--table", str(table), "--resume", "-q"])
    assert out.exit_code == 0, out.output
    frame = pd.read_csv(table).set_index("scan")
    assert frame.loc[first, "quality"] != 0.123 and frame.loc[first, "surface_version"] == SURFACE_VERSION
    assert frame.loc["elsewhere.png", "quality"] == 0.123


def test_resume_refuses_a_table_fitted_with_other_settings(people, tmp_path):
    """Resuming with another method, component count or model would mix fits that do not
    compare: refused with one line, the table left as it was; the summary counts the scans
    asked for, not every row the table holds."""
    table = tmp_path / "fits.csv"
    runner = CliRunner()
    alice = [str(p) for p in sorted((people / "alice").glob("*.png"))]
    assert runner.invoke(cli, ["fit", *alice, "--table", str(table), "-q"]).exit_code == 0
    before = table.read_bytes()
    for extra, said in ((["--components", "10"], "components 20, this run asks for components 10"),
                        (["--method", "crs2"], "method gauss-newton, components 20, this run asks "
                                                "for method crs2, components 10"),
                        (["--median", "5"], 'prepared with median_px 0, this run asks for median_px 5'),
                        (["--no-expression"], 'expression null, this run asks for expression false'),
                        (["--intrinsics", "kinect-v2"], 'intrinsics "auto", this run asks for intrinsics "kinect-v2"')):
        out = runner.invoke(cli, ["fit", alice[0], "--table", str(table), "--resume", *extra])
        assert out.exit_code == 2 and said in out.output and len(out.output.splitlines()) == 1, out.output
        assert table.read_bytes() == before
    out = runner.invoke(cli, ["fit", alice[0], "--table", str(table), "--resume"])
    assert out.exit_code == 0 and "fitted 1 of 1 scans" in out.output, out.output
    assert len(pd.read_csv(table)) == 2


def test_many_scans_without_a_table_and_the_exit_codes(people, tmp_path):
    runner = CliRunner()
    out = runner.invoke(cli, ["fit", str(people / "alice" / "1.png"), str(people / "bob" / "3.png")])
    assert out.exit_code == 0 and out.output.count(": ok: RMSE") == 2
    out = runner.invoke(cli, ["fit", str(people / "bob" / "broken.png"), str(tmp_path / "missing.png")])
    assert out.exit_code == 2
    table = tmp_path / "bad.csv"  # nothing readable: bad input, no table and no journal left
    out = runner.invoke(cli, ["fit", str(people / "bob" / "broken.png"), str(tmp_path / "missing.png"),
                              "--table", str(table)])
    assert out.exit_code == 2 and "none of the 2 scans could be read" in out.output, out.output
    assert "broken.png" in out.output and not table.exists() and not journal_path(table).exists()
    out = runner.invoke(cli, ["fit", str(people), "--json", str(tmp_path / "x.json")])
    assert out.exit_code == 2 and "many scans go into --table" in out.output
    out = runner.invoke(cli, ["fit", str(people), "--table", str(tmp_path / "t.xlsx")])
    assert out.exit_code == 2 and ".csv or .parquet" in out.output


def test_dask_gives_the_same_rows_as_a_local_run(people, tmp_path):
    pytest.importorskip("dask.distributed")
    pytest.importorskip("pyarrow")
    runner = CliRunner()
    scans = [str(people / "alice" / "1.png"), str(people / "bob" / "3.png")]
    assert runner.invoke(cli, ["fit", *scans, "--table", str(tmp_path / "local.parquet")]).exit_code == 0
    out = runner.invoke(cli, ["fit", *scans, "--table", str(tmp_path / "dask.parquet"), "--scheduler", "local:2"])
    assert out.exit_code == 0, out.output
    local, dask = pd.read_parquet(tmp_path / "local.parquet"), pd.read_parquet(tmp_path / "dask.parquet")
    assert list(local.scan) == list(dask.scan) and list(local.status) == list(dask.status)
    numbers = [c for c in local.select_dtypes("number").columns
               if not c.endswith("_s") and c in dask.select_dtypes("number").columns]
    assert len(numbers) > 30
    # Not to the bit here: this test process loaded numpy before pointface.cli could ask for one
    # BLAS thread, and two BLAS threads round differently (1e-13). A CLI run is single-threaded
    # from the start: benchmarks/batch_speed.py finds one process, two workers and Dask equal to
    # the bit, and test_a_killed_batch_resumes_to_the_same_table compares two CLI runs so.
    assert np.allclose(local[numbers], dask[numbers], rtol=0, atol=1e-9, equal_nan=True)


def test_a_killed_batch_resumes_to_the_same_table(tmp_path):
    """kill -9 in the middle of a table run, then --resume: only the missing scans are fitted
    and the table equals an uninterrupted run's (timings aside)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "data" / "people"
    command = [sys.executable, "-m", "pointface.cli", "fit", str(root), "--table"]
    table = tmp_path / "killed.csv"
    process = subprocess.Popen(command + [str(table), "-q"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    journal = journal_path(table)
    deadline = time.time() + 120
    while time.time() < deadline and (not journal.exists() or journal.read_text().count("\n") < 3):
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    finished = [json.loads(line) for line in journal.read_text().splitlines() if line.endswith("}")]
    assert 3 <= len(finished) < 12 and not table.exists()
    out = subprocess.run(command + [str(table), "--resume"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    full = tmp_path / "full.csv"
    assert subprocess.run(command + [str(full), "-q"]).returncode == 0
    a, b = pd.read_csv(table), pd.read_csv(full)
    kept = a.set_index("scan")
    for row in (r for r in finished if r["status"] != "error"):  # not fitted again: timings survive
        assert kept.loc[row["scan"], "fit_s"] == pytest.approx(row["fit_s"])
    assert list(a.scan) == list(b.scan) and list(a.status) == list(b.status)
    numbers = [c for c in b.select_dtypes("number").columns if not c.endswith("_s")]
    assert np.array_equal(a[numbers], b[numbers], equal_nan=True)


def test_resume_after_a_torn_line_keeps_every_finished_row(people, tmp_path):
    """A torn last line must not swallow the next run's first row, and text columns stay text."""
    table = tmp_path / "fits.csv"
    first = str(people / "alice" / "1.png")
    journal_path(table).write_text(json.dumps({"scan": first, "person": "007", "status": "ok",
                                               "quality": 0.5}) + "\n" + '{"scan": "half')
    from pointface.batch import fit_to_table, read_rows

    seen = []

    def journal_holds_the_new_row(row):  # what a second kill right now would leave behind
        seen.append(row["scan"] in {r["scan"] for r in read_rows(table)})

    fit_to_table([first, str(people / "alice" / "2.png")], table, resume=True,
                 on_done=journal_holds_the_new_row)
    assert seen == [True]
    runner = CliRunner()
    frame = pd.read_csv(table, dtype={"person": str})
    assert len(frame) == 2 and frame.set_index("scan").loc[first, "person"] == "007"
    again = runner.invoke(cli, ["fit", str(people / "alice"), "--table", str(table), "--resume"])
    assert again.exit_code == 0 and len(pd.read_csv(table)) == 2


def test_local_workers_get_one_thread_unless_the_user_chose(monkeypatch):
    """The worker pool fit_many uses sets OMP_NUM_THREADS=1 in every worker (two workers with two
    OpenMP threads each fought over two cores), and one hypothesis-verification thread (the
    frames keep the cores busy); a value the user set wins."""
    from pointface.pipeline import local_pool

    import os

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("POINTFACE_THREADS", raising=False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    # A pool started before the user's setting changed: a forkserver started then serves every
    # later pool's workers its environment of that time (this test failed when another test's
    # pool had run first).
    with local_pool(1) as pool:
        pool.submit(os.getpid).result()
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    # os.getenv itself, not a helper from this module: importing the tests (and through them
    # pointface.cli) in the worker would set the variable there by itself.
    with local_pool(2) as pool:
        seen = [pool.submit(os.getenv, name).result()
                for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "POINTFACE_THREADS")]
    assert seen == ["1", "3", "1"]


def _worker_environment(*names):
    import os

    return tuple(os.environ.get(name) for name in names)


def test_local_dask_workers_fit_single_threaded_without_malloc_trimming():
    """Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 by default, which made every fit 18 %
    slower; `local:N` workers start without it (and with Dask's own one OpenMP thread)."""
    pytest.importorskip("dask.distributed")
    from pointface.pipeline import dask_client

    with dask_client("local:1") as client:
        assert client.submit(_worker_environment, "OMP_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_",
                             "POINTFACE_THREADS", pure=False).result() == ("1", None, "1")


def test_a_fit_with_too_few_inliers_for_a_residual_still_gets_its_row():
    """quality.assess leaves robust_residual_mm None when fewer than 20 vertices found the scan;
    the table row must say nothing there instead of failing the whole batch (it did)."""
    from pointface.dataset import fit_row
    from pointface.fitting.result import FitResult
    from pointface.pose import Pose

    result = FitResult(shape_coefficients=(), expression_coefficients=(), pose=Pose(), metrics={},
                       initial_metrics={}, method="gauss-newton", model_name="m", model_path="",
                       model_fingerprint="f", timings={"fit_s": 0.2}, status="implausible",
                       reasons=("fewer than 20 of the face's vertices found the scan",),
                       checks={"inlier_share": 0.0, "robust_residual_mm": None})
    row = fit_row(result, person="p", scan="s.png")
    assert row["status"] == "implausible" and row["inlier_share"] == 0.0
    assert "robust_residual_mm" not in row


def test_resume_knows_a_scan_by_its_file_not_by_how_its_path_was_typed(people, tmp_path, monkeypatch):
    table = tmp_path / "fits.csv"
    monkeypatch.chdir(people)
    first = CliRunner().invoke(cli, ["fit", "alice/1.png", "--table", str(table)])
    assert first.exit_code == 0, first.output
    fitted_s = pd.read_csv(table).fit_s[0]
    again = CliRunner().invoke(cli, ["fit", str(people / "alice" / "1.png"), "--table", str(table), "--resume"])
    assert again.exit_code == 0, again.output
    frame = pd.read_csv(table)
    assert len(frame) == 1 and frame.fit_s[0] == fitted_s  # one row, not fitted again
    assert isinstance(frame.sha256[0], str) and len(frame.sha256[0]) == 64


def test_a_second_run_on_a_table_being_written_and_a_fresh_run_over_a_journal_are_refused(people, tmp_path):
    import fcntl

    table = tmp_path / "fits.csv"
    scan = str(people / "alice" / "1.png")
    with open(journal_path(table), "a") as held:  # another run writing this table
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        out = CliRunner().invoke(cli, ["fit", scan, "--table", str(table), "--resume"])
        assert out.exit_code == 2 and "another pointface run is writing this table" in out.output
    row = json.dumps({"scan": scan, "person": "alice", "status": "ok", "quality": 0.5}) + "\n"
    journal_path(table).write_text(row)  # what an interrupted run left
    out = CliRunner().invoke(cli, ["fit", scan, "--table", str(table)])
    assert out.exit_code == 2 and "an interrupted run left 1 finished fit(s)" in out.output
    assert journal_path(table).read_text() == row and not table.exists()


def test_a_bad_scheduler_is_one_line_and_leaves_no_journal(people, tmp_path):
    table = tmp_path / "fits.csv"
    for scheduler in ("foo", "local:0", "local:1000"):
        out = CliRunner().invoke(cli, ["fit", str(people / "alice" / "1.png"), "--table", str(table),
                                       "--scheduler", scheduler])
        assert out.exit_code == 2 and out.output.count("\n") == 1, out.output
        assert f"--scheduler {scheduler}: expected" in out.output
        assert not journal_path(table).exists() and not table.exists()


def test_a_finished_run_never_removes_the_journal_of_the_run_after_it(tmp_path):
    from pointface.batch import _locked_journal, _release, _remove_own

    table = tmp_path / "fits.csv"
    first = _locked_journal(table)
    first.write('{"scan": "a.png", "status": "ok"}\n')
    first.flush()
    _remove_own(first)  # the first run has written its table
    second = _locked_journal(table)  # the next run starts before the first has closed
    _release(first, table)
    assert journal_path(table).exists() and not second.closed
    second.write('{"scan": "b.png", "status": "ok"}\n')
    _release(second, table)
    assert '"b.png"' in journal_path(table).read_text()


def test_an_undecodable_journal_is_no_traceback(people, tmp_path):
    table = tmp_path / "fits.csv"
    journal_path(table).write_bytes(b"\xff\xfe\n")
    out = CliRunner().invoke(cli, ["fit", str(people / "bob" / "broken.png"), "--table", str(table)])
    assert out.exit_code == 2 and "Traceback" not in out.output and out.exception.__class__ is SystemExit
