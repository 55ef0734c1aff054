"""The notebook walkthrough in docs/ runs from start to end on the sample data in data/."""
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_walkthrough_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("POINTFACE_WALKTHROUGH_OUT", str(tmp_path))
    runpy.run_path(str(ROOT / "docs" / "walkthrough.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "ok sidecar" in out and "person01 -> person01" in out
    assert (tmp_path / "fit.png").stat().st_size > 10_000 and (tmp_path / "gallery.sqlite").exists()
