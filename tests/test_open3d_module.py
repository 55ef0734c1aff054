"""pointface imports Open3D without dash (its plotly viewer's web stack), and nothing else sees the
difference. Each case runs in a fresh interpreter: which modules a process has is the point."""
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(code: str, path: str = "") -> subprocess.CompletedProcess:
    env_path = f"{path}:{REPO}" if path else str(REPO)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"})


def test_open3d_comes_without_dash_and_its_plotly_viewer_still_finds_the_real_dash():
    out = _run("""
        import sys
        from pointface.open3d_module import open3d
        o3d = open3d()
        assert o3d.geometry.PointCloud() is not None
        assert "dash" not in sys.modules, "dash was imported with open3d"
        import dash
        assert hasattr(dash, "__file__"), "import dash gave the stand-in"
        viewer = sys.modules["open3d.visualization.draw_plotly"]
        assert viewer.html.Div is dash.html.Div
        assert open3d() is o3d
        print("ok")
    """)
    assert out.stdout.strip() == "ok", out.stderr


def _fake_packages(root, files: dict[str, str]) -> str:
    """Write {relative path: source} under root (packages for the child's path); root as str."""
    for name, source in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(source)
    return str(root)


# With a fake dash and open3d on the path: pointface's open3d() gives the fake open3d, built on
# the fake (real, to it) dash, and the dash left in sys.modules is that file, not the stand-in.
IMPORTED_AS_IT_IS = """
    import sys
    from pointface.open3d_module import open3d
    o3d = open3d()
    assert o3d.Div == "the real one", o3d.Div
    assert hasattr(sys.modules["dash"], "__file__")
    print("ok")
"""


def test_an_open3d_that_imports_dash_differently_is_imported_as_it_is(tmp_path):
    path = _fake_packages(tmp_path, {"dash/__init__.py": "", "dash/parts.py": "Div = 'the real one'\n",
                                     "open3d/__init__.py": "from dash.parts import Div\n"})
    out = _run(IMPORTED_AS_IT_IS, path=path)
    assert out.stdout.strip() == "ok", out.stderr


def test_an_open3d_that_uses_a_dash_name_while_it_is_imported_gets_the_real_dash(tmp_path):
    path = _fake_packages(tmp_path, {"dash/__init__.py": "from . import html\n",
                                     "dash/html.py": "Div = 'the real one'\n",
                                     "open3d/__init__.py": "import dash\nDiv = dash.html.Div\n"})
    out = _run(IMPORTED_AS_IT_IS, path=path)
    assert out.stdout.strip() == "ok", out.stderr


def test_a_thread_asking_while_open3d_is_imported_waits_for_the_whole_module(tmp_path):
    path = _fake_packages(tmp_path, {"open3d/__init__.py":
                                     "import builtins, time\nbuiltins.IMPORTING.set()\ntime.sleep(0.3)\nREADY = True\n"})
    out = _run("""
        import builtins, threading
        from pointface.open3d_module import open3d
        builtins.IMPORTING = threading.Event()
        first = threading.Thread(target=open3d)
        first.start()
        builtins.IMPORTING.wait()  # the first import is in its sleep, open3d half initialised
        assert getattr(open3d(), "READY", False), "got a half-imported open3d"
        first.join()
        print("ok")
    """, path=path)
    assert out.stdout.strip() == "ok", out.stderr
