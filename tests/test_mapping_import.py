"""Open3D imported without the parts dynslam never uses (dynslam.deferred_import.import_deferring)."""

import subprocess
import sys
import textwrap

from dynslam.deferred_import import import_deferring


def _fake_package(root, name):
    """A package whose __init__ imports a heavy subpackage and a function of a plotting module,
    as open3d's does with open3d.ml and open3d.visualization.draw_plotly; each module's code
    appends its name to the package's RAN list when it runs."""
    pkg = root / name
    (pkg / "heavy").mkdir(parents=True)
    (pkg / "vis").mkdir()
    (pkg / "ran.py").write_text("RAN = []\n")
    (pkg / "__init__.py").write_text(textwrap.dedent(f"""
        from {name}.ran import RAN
        RAN.append("init")
        import {name}.heavy
        import {name}.vis
        VALUE = 7
    """))
    (pkg / "heavy" / "__init__.py").write_text(textwrap.dedent(f"""
        from {name}.ran import RAN
        RAN.append("heavy")
        from . import part
        ANSWER = part.X * 6
    """))
    (pkg / "heavy" / "part.py").write_text("X = 7\n")
    (pkg / "vis" / "__init__.py").write_text("from .plot import draw, serve\n")
    (pkg / "vis" / "plot.py").write_text(textwrap.dedent(f"""
        from {name}.ran import RAN
        RAN.append("plot")
        def draw(x, scale=1):
            return ("drawn", x * scale)
        def serve():
            return "served"
    """))


def test_deferred_submodules_run_at_first_use(tmp_path, monkeypatch):
    name = "dynslam_fake_o3d"
    _fake_package(tmp_path, name)
    monkeypatch.syspath_prepend(str(tmp_path))
    for mod in [m for m in sys.modules if m.startswith(name)]:
        monkeypatch.delitem(sys.modules, mod)
    try:
        top = import_deferring(name, {f"{name}.heavy": (), f"{name}.vis.plot": ("draw", "serve")})
        ran = sys.modules[f"{name}.ran"].RAN
        assert top.VALUE == 7 and ran == ["init"]  # imported, the two deferred modules not run
        assert top.heavy.__name__ == f"{name}.heavy" and ran == ["init"]  # dunder look-ups do not load
        assert top.heavy.ANSWER == 42 and ran == ["init", "heavy"]  # first attribute: its code ran, once
        assert sys.modules[f"{name}.heavy"] is top.heavy and top.heavy.part.X == 7
        assert top.vis.draw(3, scale=2) == ("drawn", 6) and ran == ["init", "heavy", "plot"]
        assert top.vis.serve() == "served" and ran.count("plot") == 1
        assert import_deferring(name, {}) is top  # already imported: nothing to do
    finally:
        for mod in [m for m in sys.modules if m.startswith(name)]:
            del sys.modules[mod]


def test_open3d_without_ml_and_plotly():
    """In a fresh interpreter: the map's Open3D import leaves out scikit-learn, pandas and Dash
    (open3d.ml and draw_plotly are stand-ins until used), and the map's Open3D calls work."""
    code = textwrap.dedent("""
        import sys
        from dynslam.mapping import _o3d
        o3d, o3c = _o3d()
        heavy = [m for m in ("sklearn", "pandas", "dash", "plotly") if m in sys.modules]
        grid = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                             attr_channels=((1), (1)), voxel_size=0.02, block_resolution=8,
                                             block_count=10, device=o3c.Device("CPU:0"))
        print(heavy, type(o3d.ml).__name__, o3d.visualization.draw_plotly.__name__, grid.hashmap().size())
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "_DeferredModule", "draw_plotly", "0"]
