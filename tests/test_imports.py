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
               "taichi_slides.scenes", "taichi_slides.recorder", "taichi_slides.recorder.layout",
               "taichi_slides.recorder.errors", "taichi_slides.recorder.claim", "taichi_slides.recorder.reader",
               "taichi_slides.recorder.writer", "taichi_slides.recorder.failures", "taichi_slides.recorder_process",
               "taichi_slides.render", "taichi_slides.render.maps", "taichi_slides.render.movies",
               "taichi_slides.render.jobs", "taichi_slides.render.cli",
               "taichi_slides.sweep", "taichi_slides.analysis"]
FIGURE_SCRIPTS = ["paper", "reproduce", "repro_analysis", "repro_draw", "repro_results"]


def _modules(folder: str, package: str) -> list[str]:
    """The package's modules and subpackages, as dotted names (`__main__` runs a command: left out)."""
    names = []
    for f in sorted(os.listdir(folder)):
        path = os.path.join(folder, f)
        if os.path.isdir(path) and os.path.exists(os.path.join(path, "__init__.py")):
            names += [f"{package}.{f}", *_modules(path, f"{package}.{f}")]
        elif f.endswith(".py") and f not in ("__init__.py", "__main__.py"):
            names.append(f"{package}.{f[:-3]}")
    return names


ALL_MODULES = sorted(_modules(os.path.join(ROOT, "taichi_slides"), "taichi_slides"))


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


def test_every_split_module_is_listed_and_render_runs_as_a_module(tmp_path):
    """The subpackages' modules are in the lists above, and `python -m taichi_slides.render`
    (the package's __main__) answers a refusal in one line, exit status 2."""
    split = [m for m in ALL_MODULES if m.startswith(("taichi_slides.recorder.", "taichi_slides.render."))]
    assert len(split) == 10 and set(split) <= set(TAICHI_FREE)
    env = {**os.environ, "PYTHONPATH": ROOT}
    proc = subprocess.run([sys.executable, "-m", "taichi_slides.render", str(tmp_path / "none.h5")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"render: error: run file {tmp_path / 'none.h5'} does not exist"
