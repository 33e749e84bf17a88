"""Reading run files imports no Taichi, and every module imports on its own.

Each check runs in a fresh interpreter: this test session has Taichi loaded.
"""
import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What reads files or draws: the schema, the reader, the renderer, sweeps, the
# analysis, and the reproduction but its variant stepper (it reads the files the
# sweeps write and draws the figures).
TAICHI_FREE = ["taichi_slides.schema", "taichi_slides.config", "taichi_slides.lattice",
               "taichi_slides.scenes", "taichi_slides.recorder", "taichi_slides.recorder.layout",
               "taichi_slides.recorder.errors", "taichi_slides.recorder.claim", "taichi_slides.recorder.reader",
               "taichi_slides.recorder.writer", "taichi_slides.recorder.failures", "taichi_slides.recorder.live",
               "taichi_slides.recorder.recovery", "taichi_slides.recorder.journal", "taichi_slides.recorder.fold",
               "taichi_slides.recorder.h5chunk", "taichi_slides.recorder.process", "taichi_slides.h5chunk",
               "taichi_slides.soak", "taichi_slides.recorder_process", "taichi_slides.slurm", "taichi_slides.slurm_task",
               "taichi_slides.render", "taichi_slides.render.maps", "taichi_slides.render.movies",
               "taichi_slides.render.jobs", "taichi_slides.render.cli",
               "taichi_slides.sweep", "taichi_slides.analysis", "taichi_slides.c_reference"]
REPRODUCTION = ["taichi_slides.paper", "taichi_slides.paper.numbers", "taichi_slides.paper.campaign",
                "taichi_slides.paper.experiments", "taichi_slides.paper.draw", "taichi_slides.paper.results",
                "taichi_slides.paper.study",
                "taichi_slides.paper.asymptotics"]


def _modules() -> list:
    """Every module and subpackage of taichi_slides, by name (a __main__ would run its command)."""
    out = []
    for folder, dirs, files in os.walk(os.path.join(ROOT, "taichi_slides")):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        package = os.path.relpath(folder, ROOT).replace(os.sep, ".")
        out += [package if f == "__init__.py" else f"{package}.{f[:-3]}" for f in files
                if f.endswith(".py") and f != "__main__.py"]
    return sorted(m for m in out if m != "taichi_slides")


ALL_MODULES = _modules()
ANALYSIS = [m for m in ALL_MODULES if m.startswith("taichi_slides.analysis.")]
# the analysis' layers, lowest first: a module imports only modules before it (no cycles)
ANALYSIS_ORDER = ["bootstrap", "tally", "histograms", "estimators", "windows", "distributions", "geometry", "outflow",
                  "state", "scaling", "pooling", "transition", "convergence", "fss", "bounds", "criticality", "pipeline",
                  "transition_scan", "negative_control", "dp_control"]


def run_python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ROOT}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)


def test_readers_renderer_sweep_analysis_and_reproduction_import_no_taichi():
    code = ("import importlib, sys\n"
            f"for m in {TAICHI_FREE + REPRODUCTION!r}:\n"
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


@pytest.mark.parametrize("module", ANALYSIS)
def test_every_analysis_module_imports_alone_without_taichi(module):
    proc = run_python(f"import sys, {module}\nassert 'taichi' not in sys.modules, sorted(sys.modules)\n")
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_analysis_modules_import_only_lower_layers():
    names = sorted(m.rsplit(".", 1)[1] for m in ANALYSIS)
    assert names == sorted(ANALYSIS_ORDER), "a new analysis module needs its place in ANALYSIS_ORDER"
    for k, name in enumerate(ANALYSIS_ORDER):
        path = os.path.join(ROOT, "taichi_slides", "analysis", name + ".py")
        tree = ast.parse(open(path).read())
        used = {n.module.split(".")[0] for n in ast.walk(tree)
                if isinstance(n, ast.ImportFrom) and n.level == 1 and n.module}
        assert used <= set(ANALYSIS_ORDER[:k]), f"{name} imports {sorted(used - set(ANALYSIS_ORDER[:k]))}"
        assert not any(isinstance(n, ast.ImportFrom) and n.level == 1 and not n.module for n in ast.walk(tree)), \
            f"{name}: `from . import` reaches the package itself"


def test_every_split_module_is_listed_and_render_runs_as_a_module(tmp_path):
    """The subpackages' modules are in the lists above, and `python -m taichi_slides.render`
    (the package's __main__) answers a refusal in one line, exit status 2."""
    split = [m for m in ALL_MODULES if m.startswith(("taichi_slides.recorder.", "taichi_slides.render."))]
    assert len(split) == 16 and set(split) <= set(TAICHI_FREE)
    env = {**os.environ, "PYTHONPATH": ROOT}
    proc = subprocess.run([sys.executable, "-m", "taichi_slides.render", str(tmp_path / "none.h5")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"render: error: run file {tmp_path / 'none.h5'} does not exist"


def test_modules_stay_a_size_one_can_read():
    """No module of the package over 700 lines, none of the analysis over 500 (issue 21)."""
    too_long = []
    for module in ALL_MODULES:
        path = os.path.join(ROOT, *module.split("."))
        path = os.path.join(path, "__init__.py") if os.path.isdir(path) else path + ".py"
        with open(path, encoding="utf-8") as f:
            lines = sum(1 for _ in f)
        limit = 500 if module.startswith("taichi_slides.analysis") else 700
        if lines > limit:
            too_long.append(f"{module}: {lines} > {limit}")
    assert not too_long, too_long
