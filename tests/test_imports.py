"""Reading run files imports no Taichi, and every module imports on its own.

Each check runs in a fresh interpreter: this test session has Taichi loaded.
"""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What reads files or draws: the schema, the reader, the renderer, sweeps, the
# analysis, and the figure scripts (which read the files the sweeps write).
TAICHI_FREE = ["taichi_slides.schema", "taichi_slides.config", "taichi_slides.lattice",
               "taichi_slides.scenes", "taichi_slides.recorder", "taichi_slides.recorder_process",
               "taichi_slides.render",
               "taichi_slides.sweep", "taichi_slides.analysis"]
FIGURE_SCRIPTS = ["paper", "reproduce", "repro_analysis", "repro_draw", "repro_results"]
ALL_MODULES = sorted(f"taichi_slides.{f[:-3]}" for f in os.listdir(os.path.join(ROOT, "taichi_slides"))
                     if f.endswith(".py") and f != "__init__.py")


def run_python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "scripts")])}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)


def test_readers_renderer_sweep_analysis_and_figure_scripts_import_no_taichi():
    code = ("import importlib, sys\n"
            f"for m in {TAICHI_FREE + FIGURE_SCRIPTS!r}:\n"
            "    importlib.import_module(m)\n"
            "    assert 'taichi' not in sys.modules, m\n"
            "from taichi_slides.recorder.layout import library_versions\n"
            "print(library_versions()['taichi'])\n"
            "assert 'taichi' not in sys.modules\n")
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import taichi
    assert proc.stdout.strip() == ".".join(map(str, taichi.__version__))  # the version is still reported


def test_every_module_imports_alone():
    """A module that imports only after another one did hides a cycle or a missing import.

    One interpreter, with the package dropped from sys.modules before each
    module (Taichi itself stays loaded: re-importing it is what costs time).
    """
    code = ("import importlib, sys\n"
            f"for m in {ALL_MODULES!r}:\n"
            "    for k in [k for k in sys.modules if k.split('.')[0] == 'taichi_slides']:\n"
            "        del sys.modules[k]\n"
            "    importlib.import_module(m)\n")
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr[-2000:]
