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


def test_many_scans_without_a_table_and_the_exit_codes(people, tmp_path):
    runner = CliRunner()
    out = runner.invoke(cli, ["fit", str(people / "alice" / "1.png"), str(people / "bob" / "3.png")])
    assert out.exit_code == 0 and out.output.count(": ok: RMSE") == 2
    out = runner.invoke(cli, ["fit", str(people / "bob" / "broken.png"), str(tmp_path / "missing.png")])
    assert out.exit_code == 2
    out = runner.invoke(cli, ["fit", str(people), "--json", str(tmp_path / "x.json")])
    assert out.exit_code == 2 and "many scans go into --table" in out.output
    out = runner.invoke(cli, ["fit", str(people), "--table", str(tmp_path / "t.xlsx")])
    assert out.exit_code == 2 and ".csv or .parquet" in out.output


def test_dask_gives_the_same_rows_as_a_local_run(people, tmp_path):
    pytest.importorskip("dask.distributed")
    pytest.importorskip("pyarrow")
    runner = CliRunner()
    scans = [str(people / "alice" / "1.png"), str(people / "bob" / "3.png")]
    assert runner.invoke(cli, ["fit", *scans, "--table", str(tmp_path / "local.csv")]).exit_code == 0
    out = runner.invoke(cli, ["fit", *scans, "--table", str(tmp_path / "dask.parquet"), "--scheduler", "local:2"])
    assert out.exit_code == 0, out.output
    local, dask = pd.read_csv(tmp_path / "local.csv"), pd.read_parquet(tmp_path / "dask.parquet")
    assert list(local.scan) == list(dask.scan) and list(local.status) == list(dask.status)
    numbers = [c for c in local.select_dtypes("number").columns
               if not c.endswith("_s") and c in dask.select_dtypes("number").columns]
    assert len(numbers) > 30
    assert np.allclose(local[numbers], dask[numbers], rtol=0, atol=1e-9, equal_nan=True)
