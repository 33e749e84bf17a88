"""The background writer (`recorder_process`): the same file as inline, the same guarantees.

The runs that need their own process (a signal to the run, a killed run) say why.
"""
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from taichi_slides import runner
from taichi_slides.config import RunConfig
from taichi_slides.recorder.claim import host_name
from taichi_slides.recorder.reader import read_run
from taichi_slides.recorder_process import BackgroundWriter

from .cli_helpers import digest, restore_runtime, run_cli  # noqa: F401 (autouse fixture)

TINY = ["--L", "8", "--width", "6", "--mu0", "0.6", "--transient", "50", "--quiet", "--batch", "64"]
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COUNTS = ("grains_recorded", "grains_per_replica", "target_per_replica", "replicas", "avalanches",
          "mean_outflow", "mean_mass", "mean_height", "transient_grains", "transient_settled")


def same_contents(a, b, config=True):
    """Records, state, maps and the summary's counts (not its timings) are equal, and
    (`config`) the stored configuration."""
    a, b = read_run(str(a)), read_run(str(b))
    assert sorted(a.records) == sorted(b.records)
    for k in a.records:
        np.testing.assert_array_equal(a.records[k], b.records[k], err_msg=k)
    for k in ("heights", "grains"):
        np.testing.assert_array_equal(a.state[k], b.state[k], err_msg=k)
    for group in ("totals", "start_totals"):
        for k in a.state[group]:
            np.testing.assert_array_equal(a.state[group][k], b.state[group][k], err_msg=k)
    for k in a.maps:
        np.testing.assert_array_equal(a.maps[k], b.maps[k], err_msg=k)
    assert {k: a.summary[k] for k in COUNTS} == {k: b.summary[k] for k in COUNTS}
    assert a.status == b.status and (not config or a.attrs["config"] == b.attrs["config"])


@pytest.fixture
def children(monkeypatch):
    """The writer processes started by runs in this test process."""
    started = []
    plain = BackgroundWriter.__init__

    def noted(self, *args, **kwargs):
        plain(self, *args, **kwargs)
        started.append(self._proc)
    monkeypatch.setattr(BackgroundWriter, "__init__", noted)
    return started


def state_of(pid):
    """A process's state letter (Z: a zombie), or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None


def children_of(pid):
    found = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        found.append(int(name))
            except (OSError, ValueError, IndexError):
                pass
    return found


def start_run(tmp_path, *args):
    """A simulate process (its own: it gets a signal), its stderr in a file (the writer
    child inherits it, and outlives a killed run for a moment)."""
    err = open(tmp_path / "stderr.txt", "w")
    proc = subprocess.Popen([sys.executable, "-m", "taichi_slides.simulate", *map(str, args)],
                            env={**os.environ, "PYTHONPATH": REPO}, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)  # its own process group, as a shell's job
    err.close()
    return proc


def wait_until_recording(tmp_path, proc):
    """Until the run's progress bar shows recorded grains (the bar is on: no --quiet)."""
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        text = (tmp_path / "stderr.txt").read_text()
        bars = [b for b in text.replace("\r", "\n").splitlines() if b.startswith("recording")]
        done = re.search(r"\| *([0-9.]+)[kMG]?/", bars[-1]) if bars else None  # "| 12.3k/1.00G"
        if done and float(done.group(1)) > 0:
            return
        time.sleep(0.05)
    raise AssertionError(f"the run did not start recording: {(tmp_path / 'stderr.txt').read_text()}")


def test_process_and_inline_write_the_same_file_and_the_child_is_reaped(tmp_path, children):
    args = [*TINY, "--grains", 3000, "--replicas", 3, "--maps", "--seed", 4]
    for writer in ("process", "inline"):
        assert run_cli(*args, "--writer", writer, "--out", tmp_path / f"{writer}.h5") == 0
    same_contents(tmp_path / "process.h5", tmp_path / "inline.h5")
    assert [leg["writer"] for leg in json.loads(read_run(str(tmp_path / "process.h5")).attrs["legs"])] \
        == ["process"]
    assert len(children) == 1 and children[0].returncode == 0  # waited for: no zombie
    assert state_of(children[0].pid) is None
    # a resume in either mode continues either file bit for bit
    for name, writer in (("process.h5", "inline"), ("inline.h5", "process")):
        assert run_cli("--resume", "--out", tmp_path / name, "--grains", 500, "--writer", writer,
                       "--quiet") == 0
    same_contents(tmp_path / "process.h5", tmp_path / "inline.h5")
    assert sorted(os.listdir(tmp_path)) == ["inline.h5", "process.h5"]
    assert len(children) == 2 and state_of(children[1].pid) is None


def test_auto_takes_a_process_only_when_a_core_is_free(monkeypatch):
    monkeypatch.setattr(runner.os, "cpu_count", lambda: 4)
    assert runner.writer_mode(RunConfig(threads=3)) == "process"
    assert runner.writer_mode(RunConfig(threads=4)) == "inline"
    assert runner.writer_mode(RunConfig()) == "inline"  # all cores
    assert runner.writer_mode(RunConfig(threads=4, writer="process")) == "process"
    assert runner.writer_mode(RunConfig(threads=1, writer="inline")) == "inline"


def test_a_bad_writer_is_refused_in_one_line(tmp_path, capsys):
    assert run_cli(*TINY, "--writer", "thread", "--out", tmp_path / "n.h5") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--writer" in err[0] and "auto" in err[0] and "inline" in err[0], err
    cfg = tmp_path / "c.toml"
    cfg.write_text('writer = "thread"\n')
    assert run_cli(*TINY, "--config", cfg, "--out", tmp_path / "n.h5") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["simulate: error: writer must be one of auto, process, inline, got 'thread'"], err
    assert os.listdir(tmp_path) == ["c.toml"]


def test_the_writer_child_imports_no_taichi(tmp_path):
    writer = BackgroundWriter(str(tmp_path / "f.h5"))
    try:
        writer.open_new(*_tiny_file_args())
        with open(f"/proc/{writer.pid}/maps") as fh:
            libraries = {line.split()[-1] for line in fh if "/" in line}
        assert any("h5py" in lib for lib in libraries)  # it has loaded what it writes with
        assert not [lib for lib in libraries if f"{os.sep}taichi{os.sep}" in lib]
    finally:
        writer.abandon()
    assert state_of(writer.pid) is None and os.listdir(tmp_path) == []


def _tiny_file_args():
    from taichi_slides.config import ModelConfig
    run = RunConfig(grains=10, replicas=1)
    return ModelConfig(L=4, mu0=0.5), run.to_dict(), "default", run.recorded_fields, False


@pytest.mark.parametrize("ctrl_c", [False, True], ids=["sigterm_to_the_run", "sigint_to_the_group"])
def test_a_stopped_run_in_process_mode_leaves_a_valid_file_that_resumes_bit_identically(tmp_path, ctrl_c):
    out = tmp_path / "long.h5"
    args = ["--L", 12, "--mu0", 0.6, "--transient", 0, "--seed", 3, "--batch", 256]
    proc = start_run(tmp_path, *args, "--grains", 10**9, "--threads", 1, "--writer", "process",
                     "--out", out)
    try:
        wait_until_recording(tmp_path, proc)
        writers = children_of(proc.pid)
        if ctrl_c:  # the terminal sends it to the whole job: the writer ignores it
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        status = 128 + (signal.SIGINT if ctrl_c else signal.SIGTERM)
        assert proc.wait(timeout=120) == status, (tmp_path / "stderr.txt").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(writers) == 1 and state_of(writers[0]) is None  # reaped by the run
    part = read_run(str(out))
    n = int(part.state["recorded"])
    assert part.status == "interrupted" and n > 0 and part.records["size"].shape == (2, n)
    assert run_cli("--resume", "--out", out, "--grains", 300, "--writer", "process", "--quiet") == 0
    ref = tmp_path / "ref.h5"
    assert run_cli(*args, "--grains", n + 300, "--writer", "inline", "--out", ref, "--quiet") == 0
    same_contents(out, ref, config=False)  # their grains and threads differ
    assert sorted(os.listdir(tmp_path)) == ["long.h5", "ref.h5", "stderr.txt"]


def test_a_killed_run_leaves_its_file_and_a_readable_partial_and_the_child_exits(tmp_path):
    out = tmp_path / "good.h5"
    assert run_cli(*TINY, "--grains", 300, "--out", out) == 0
    before = digest(out)
    proc = start_run(tmp_path, *TINY[:-3], "--batch", 64, "--grains", 10**9, "--threads", 1,
                     "--writer", "process", "--out", out, "--force")
    try:
        wait_until_recording(tmp_path, proc)
        time.sleep(2.5)  # past the first checkpoint of recorded grains (runner.FLUSH_SECONDS)
        writers = children_of(proc.pid)
        proc.kill()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(writers) == 1
    deadline = time.time() + 10  # the child sees its input end, closes the file and exits
    while time.time() < deadline and state_of(writers[0]) not in (None, "Z"):
        time.sleep(0.05)
    assert state_of(writers[0]) in (None, "Z"), "the writer outlived its run"
    assert digest(out) == before
    partial = [n for n in os.listdir(tmp_path) if n.startswith("good.h5.partial-")]
    assert partial == [f"good.h5.partial-{host_name()}-{proc.pid}"]  # named by the run (host and pid), as inline
    cut = read_run(str(tmp_path / partial[0]))   # the journal reads as its last checkpoint
    assert cut.status == "running" and cut.state["recorded"] > 0
    # as the partial of a dead run beside cut.h5, the resume adopts it (folds it into cut.h5)
    os.rename(tmp_path / partial[0], tmp_path / f"cut.h5.partial-{host_name()}-{proc.pid}")
    assert run_cli("--resume", "--out", tmp_path / "cut.h5", "--grains", 100, "--quiet") == 0
    assert int(read_run(str(tmp_path / "cut.h5"), records=False).state["recorded"]) == cut.state["recorded"] + 100
