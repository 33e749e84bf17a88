"""Nothing lost, nothing clobbered: hostile input and faults on the run files (issue 11).

Each test checks the exit status, that the message is one line, and that no
earlier file changed (byte digest).  Runs are tiny; the few that need their
own process (a file size limit, an unwritable HOME, a concurrent run) say why.
"""
import json
import os
import signal
import stat
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from taichi_slides import memory, simulate
from taichi_slides.config import ModelConfig, RunConfig
from taichi_slides.recorder import claim, layout
from taichi_slides.recorder import writer as run_writer
from taichi_slides.recorder.errors import RunFileError
from taichi_slides.recorder.reader import read_run
from taichi_slides.schema import TOTAL_FIELDS

from .cli_helpers import digest, restore_runtime, run_cli  # noqa: F401 (autouse fixture)

TINY = ["--L", "8", "--width", "6", "--mu0", "0.6", "--transient", "50", "--quiet", "--batch", "64"]
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def digests(folder):
    return {p: digest(os.path.join(folder, p)) for p in sorted(os.listdir(folder))
            if os.path.isfile(os.path.join(folder, p)) and not os.path.islink(os.path.join(folder, p))}


def refused(capsys, code, args, word, status=2):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == status, (args, err)
    assert len(err) == 1 and word in err[0] and "Traceback" not in err[0], (args, err)


def subprocess_env(**extra):
    return {**os.environ, "PYTHONPATH": REPO, **extra}


@pytest.fixture
def good(tmp_path):
    """A finished tiny run, 2 x 300 grains."""
    path = tmp_path / "good.h5"
    assert run_cli(*TINY, "--grains", 300, "--out", path) == 0
    return path


# --- outputs ------------------------------------------------------------------

def test_only_a_regular_file_is_ever_replaced(tmp_path, capsys):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    (tmp_path / "to_fifo").symlink_to(fifo)
    (tmp_path / "dangling").symlink_to(tmp_path / "nothing_here")
    (tmp_path / "folder").mkdir()
    targets = {"fifo": "not a regular file", "to_fifo": "not a regular file",
               "dangling": "symlink to nothing", "folder": "directory"}
    try:  # a device node of our own (a twin of /dev/null), where we may create one
        os.mknod(tmp_path / "device", stat.S_IFCHR | 0o600, os.makedev(1, 3))
        targets["device"] = "not a regular file"
    except (PermissionError, OSError):
        pass
    before = {name: os.lstat(tmp_path / name) for name in targets}
    for name, word in targets.items():
        for force in ([], ["--force"]):
            code = run_cli(*TINY, "--grains", 10, "--out", tmp_path / name, *force)
            refused(capsys, code, (name, force), word)
    for name, st in before.items():
        now = os.lstat(tmp_path / name)
        assert (now.st_mode, now.st_ino) == (st.st_mode, st.st_ino), name
    assert not [n for n in os.listdir(tmp_path) if ".partial-" in n or n.endswith(".lock")]


def test_force_through_a_symlink_replaces_its_target_and_keeps_the_link(tmp_path, good):
    link = tmp_path / "link.h5"
    link.symlink_to(good)
    assert run_cli(*TINY, "--grains", 40, "--out", link, "--force") == 0
    assert link.is_symlink() and read_run(str(good)).records["size"].shape == (2, 40)


def test_a_second_run_on_the_same_out_is_refused_while_the_first_runs(tmp_path, capsys):
    out = tmp_path / "busy.h5"
    first = subprocess.Popen(  # its own process: the claim is per process
        [sys.executable, "-m", "taichi_slides.simulate", *TINY, "--grains", "100000000", "--out", str(out)],
        env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not any(".partial-" in n for n in os.listdir(tmp_path)):
            time.sleep(0.1)
        lock = tmp_path / "busy.h5.lock"
        assert lock.exists() and lock.read_text().split()[0] == str(first.pid)
        for force in ([], ["--force"]):
            code = run_cli(*TINY, "--grains", 10, "--out", out, *force)
            refused(capsys, code, force, f"being written by another run (pid {first.pid}")
        code = run_cli("--resume", "--out", out, "--grains", 10, "--quiet")
        refused(capsys, code, "resume", f"being written by another run (pid {first.pid}")
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=120)
    assert first.returncode == 128 + signal.SIGTERM
    assert read_run(str(out)).status == "interrupted" and not lock.exists()
    before = digest(out)
    refused(capsys, run_cli(*TINY, "--grains", 10, "--out", out), "after", "exists")
    assert digest(out) == before


def test_the_stale_claim_of_a_killed_run_is_taken_over(tmp_path):
    out = tmp_path / "s.h5"
    (tmp_path / "s.h5.lock").write_text("999999999 elsewhere\n")  # no process holds its lock
    assert run_cli(*TINY, "--grains", 20, "--out", out) == 0
    assert read_run(str(out)).status == "complete" and os.listdir(tmp_path) == ["s.h5"]


# --- checksums and damage -------------------------------------------------------

def _chunk_span(path, name):
    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(0)
        return info.byte_offset, info.size


def test_flipped_bytes_in_the_state_are_refused_on_resume_and_init(tmp_path, capsys, good):
    offset, size = _chunk_span(good, "state/height")
    raw = bytearray(good.read_bytes())
    for k in range(offset, offset + min(size, 16)):
        raw[k] ^= 0x5A
    good.write_bytes(bytes(raw))
    resume_and_init_refused(tmp_path, capsys, good, "damaged")


def test_a_flipped_byte_in_a_record_chunk_is_refused_on_resume(tmp_path, capsys):
    # the resume checks each record chunk's stored Fletcher-32 without inflating it
    # (h5chunk.verify_stored): one flipped byte in the middle chunk is found before any work
    from taichi_slides.h5chunk import verify_stored
    path = tmp_path / "rec.h5"
    assert run_cli(*TINY, "--grains", 3 * layout.record_chunk(2), "--replicas", 2, "--out", path) == 0
    with h5py.File(path, "r") as f:
        ds = f["records/size"]
        info = ds.id.get_chunk_info(1)
        verify_stored(ds, ds.shape[1])          # intact: passes
    raw = bytearray(path.read_bytes())
    raw[info.byte_offset + info.size // 2] ^= 0x10
    path.write_bytes(bytes(raw))
    with h5py.File(path, "r") as f, pytest.raises(OSError, match="Fletcher-32"):
        verify_stored(f["records/size"], f["records/size"].shape[1])
    before = digests(tmp_path)
    refused(capsys, run_cli("--resume", "--out", path, "--grains", 10, "--quiet"), "resume", "damaged")
    assert digests(tmp_path) == before


def resume_and_init_refused(tmp_path, capsys, path, word):
    """--resume of `path` and --init from it are both refused naming `word`; no file changes."""
    before = digests(tmp_path)
    refused(capsys, run_cli("--resume", "--out", path, "--grains", 10, "--quiet"), "resume", word)
    refused(capsys, run_cli(*TINY, "--init", path, "--grains", 10, "--out", tmp_path / "n.h5"), "init",
            word)
    assert digests(tmp_path) == before


def test_a_consistently_rewritten_state_fails_its_sha256(tmp_path, capsys, good):
    with h5py.File(good, "r+") as f:  # HDF5's own checksums are recomputed: only the state's catches it
        h = f["state/height"][()]
        h[0, 0, 0] += 1
        f["state/height"][...] = h
    resume_and_init_refused(tmp_path, capsys, good, "SHA-256")


def test_damaged_metadata_and_renamed_records_are_refused(tmp_path, capsys, good):
    renamed = tmp_path / "renamed.h5"
    renamed.write_bytes(good.read_bytes())
    with h5py.File(renamed, "r+") as f:
        f.move("records/size", "records/sizes")
    meta = tmp_path / "meta.h5"
    raw = bytearray(good.read_bytes())
    k = raw.find(b'"model"')  # inside the config attribute: a checksummed object header
    raw[k + 2] ^= 0x01
    meta.write_bytes(bytes(raw))
    before = digests(tmp_path)
    for path, word in ((renamed, "records"), (meta, "damaged")):
        refused(capsys, run_cli("--resume", "--out", path, "--grains", 10, "--quiet"), path, word)
        refused(capsys, run_cli(*TINY, "--init", path, "--grains", 10, "--out", tmp_path / "n.h5"),
                path, word)
        with pytest.raises(RunFileError):
            read_run(str(path))
    assert digests(tmp_path) == before


# --- write failures -------------------------------------------------------------

WRITERS = ["process", "inline"]  # the background writer process (recorder_process) and RunWriter itself


@pytest.mark.parametrize("writer", WRITERS)
def test_a_full_disk_is_one_line_and_keeps_the_old_file(tmp_path, good, writer):
    before = digest(good)
    # a file size limit makes every write past it fail (EFBIG), as a full disk does; the
    # writer process inherits it
    cmd = (f"ulimit -f 64; exec {sys.executable} -m taichi_slides.simulate {' '.join(TINY)} "
           f"--grains 200000 --out {good} --force --writer {writer}")
    proc = subprocess.run(["bash", "-c", cmd], env=subprocess_env(), capture_output=True, text=True,
                          timeout=300)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == simulate.EXIT_WRITE_FAILED, proc.stderr
    assert len(err) == 1 and "File too large" in err[0] and "unchanged" in err[0], err
    assert digest(good) == before and os.listdir(tmp_path) == ["good.h5"]


def test_a_resume_that_cannot_copy_its_file_keeps_it(tmp_path, capsys, good, monkeypatch):
    before = digest(good)

    def no_space(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(run_writer.shutil, "copyfileobj", no_space)
    monkeypatch.setattr(run_writer.os, "copy_file_range", no_space)   # the copy in the kernel, tried first
    refused(capsys, run_cli("--resume", "--out", good, "--grains", 10, "--quiet"), "copy",
            "No space left on device", status=simulate.EXIT_WRITE_FAILED)
    assert digest(good) == before and os.listdir(tmp_path) == ["good.h5"]


@pytest.mark.parametrize("writer", WRITERS)
def test_no_room_for_the_temporary_file_is_one_line(tmp_path, capsys, good, monkeypatch, writer):
    before = digest(good)
    real_open = os.open

    def full(path, *args, **kwargs):  # no inode left for the sibling NAME.partial-PID
        if ".partial-" in str(path):
            raise OSError(28, "No space left on device")
        return real_open(path, *args, **kwargs)
    monkeypatch.setattr(claim.os, "open", full)
    refused(capsys, run_cli(*TINY, "--grains", 10, "--out", good, "--force", "--writer", writer), "temp",
            "No space left on device", status=simulate.EXIT_WRITE_FAILED)
    monkeypatch.undo()
    assert digest(good) == before and os.listdir(tmp_path) == ["good.h5"]


def test_an_unwritable_home_moves_the_kernel_cache_and_says_so_once(tmp_path):
    home = tmp_path / "home"
    home.write_text("a file, so nothing can be made under it (root ignores permission bits)")
    out = tmp_path / "h.h5"
    env = subprocess_env(HOME=str(home))
    env.pop("TI_OFFLINE_CACHE_FILE_PATH", None)
    proc = subprocess.run([sys.executable, "-m", "taichi_slides.simulate", *TINY, "--grains", "20",
                           "--out", str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr  # it used to crash (SIGSEGV) at exit
    notes = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(notes) == 1 and "kernel cache" in notes[0] and "not writable" in notes[0], notes
    assert read_run(str(out)).status == "complete"


# --- input ----------------------------------------------------------------------

TOML_CASES = {
    "bool_mu0": ("mu0 = true\n", "mu0"),
    "both_spellings": ("sigma_c = 4\nsigma-c = 5\n", "twice"),
    "float_grains": ("grains = 1e3\n", "grains must be an integer"),
    "integral_float": ("L = 8.0\n", "L must be an integer"),
    "string_L": ('L = "8"\n', "L must be an integer"),
    "binary": (None, "not a text file"),
}


@pytest.mark.parametrize("name", list(TOML_CASES))
def test_config_files_follow_the_flags_rules(tmp_path, capsys, name):
    text, word = TOML_CASES[name]
    (tmp_path / "earlier.h5").write_bytes(b"an earlier file that must not change")
    cfg = tmp_path / "c.toml"
    if text is None:
        cfg.write_bytes(bytes(range(256)))
    else:
        cfg.write_text(text)
    before = digests(tmp_path)
    refused(capsys, run_cli("--config", cfg, "--out", tmp_path / "new.h5", "--quiet"), name, word)
    assert digests(tmp_path) == before


def test_integers_are_integers_on_the_command_line_too(tmp_path, capsys):
    refused(capsys, run_cli(*TINY, "--grains", "1e3", "--out", tmp_path / "n.h5"), "flag", "invalid int")
    with pytest.raises(ValueError, match="grains must be an integer"):
        RunConfig(grains=1000.0)
    with pytest.raises(ValueError, match="mu0 must be a number"):
        ModelConfig(L=8, mu0=True)
    assert not os.listdir(tmp_path)


def test_a_run_that_cannot_fit_in_memory_is_refused_naming_the_estimate(tmp_path, capsys, monkeypatch):
    refused(capsys, run_cli("--L", 8192, "--replicas", 65536, "--out", tmp_path / "n.h5", "--quiet"),
            "huge", "memory: this run needs about")
    model, run = ModelConfig(L=64, mu0=0.7), RunConfig(replicas=65536)
    need = memory.estimate_bytes(model, run)
    assert 6 * memory.GiB < need < 16 * memory.GiB  # 65536 x 64 x 64 sites, about 25 bytes each: GiBs
    # the record buffer stays small: the batch is capped for many replicas
    assert memory.engine_batch(run) * run.replicas * memory.RAW_RECORD_BYTES <= memory.RECORD_BUFFER_BYTES < 8192 * run.replicas * memory.RAW_RECORD_BYTES
    monkeypatch.setattr(memory, "available_bytes", lambda: need - 1)
    with pytest.raises(ValueError, match=f"{need / memory.GiB:.1f} GiB"):
        memory.check(model, run)
    monkeypatch.setattr(memory, "available_bytes", lambda: need)
    memory.check(model, run)  # fits exactly
    assert not os.listdir(tmp_path)


# --- large replica counts, progress, resume ------------------------------------------

def test_ten_thousand_replicas_complete_and_resume(tmp_path):
    out = tmp_path / "many.h5"
    args = ["--L", 4, "--mu0", 0.6, "--transient", 20, "--replicas", 10_000, "--quiet"]
    assert run_cli(*args, "--grains", 15, "--out", out) == 0
    assert run_cli("--resume", "--out", out, "--grains", 5, "--quiet") == 0
    d = read_run(str(out))
    assert d.records["size"].shape == (10_000, 20) and d.status == "complete"
    st = d.state
    for name in TOTAL_FIELDS:  # per-replica data are datasets, not attributes
        assert st["start_totals"][name].shape == (10_000,)
    assert (st["start_totals"]["grains"] == 20).all() and (st["totals"]["grains"] == 40).all()
    assert all(np.ndim(v) == 0 for v in d.summary.values())
    assert d.summary["grains_recorded"] == 200_000
    assert d.summary["avalanches"] == int((d.records["size"] > 0).sum())


@pytest.mark.parametrize("writer", WRITERS)
def test_resume_without_grains_finishes_the_original_target(tmp_path, capsys, writer):
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*TINY, "--grains", 600, "--out", one, "--writer", "inline") == 0
    assert run_cli(*TINY, "--grains", 600, "--out", cut, "--stop-after-batches", 2, "--writer", writer) == 130
    assert 0 < read_run(str(cut)).state["recorded"] < 600
    capsys.readouterr()
    assert run_cli("--resume", "--out", cut, "--writer", writer) == 0  # with a progress bar
    err = capsys.readouterr().err  # it counts what --grains counts: grains per replica, not 2 x 600
    assert "recording, per replica" in err and "600/600" in err and "1.20k" not in err
    a, b = read_run(str(one)), read_run(str(cut))
    for k in a.records:
        assert np.array_equal(a.records[k], b.records[k]), k
    assert np.array_equal(a.state["heights"], b.state["heights"])
    assert b.status == "complete" and b.state["target"] == 600
    before = digest(cut)
    refused(capsys, run_cli("--resume", "--out", cut, "--quiet"), "again", "already holds")
    assert digest(cut) == before


def _field_bytes(obj, seen=None) -> int:
    """Bytes of every Taichi field held by `obj` or by the objects it holds (one level)."""
    import taichi as ti
    from taichi.lang.util import to_numpy_type
    total = 0
    for value in vars(obj).values():
        if isinstance(value, ti.Field):
            total += int(np.prod(value.shape)) * np.dtype(to_numpy_type(value.dtype)).itemsize
        elif hasattr(value, "__dict__") and seen is None and not isinstance(value, type):
            total += _field_bytes(value, seen=True)
    return total


@pytest.mark.parametrize("engine", ["fast", "dense"])
def test_the_memory_estimate_counts_the_engines_fields(engine):
    from taichi_slides.dense import DenseEngine
    from taichi_slides.engine import FastEngine
    model = ModelConfig(L=32, W=24, mu0=0.5)
    run = RunConfig(replicas=5, batch=300, engine=engine, maps=True)
    cls = FastEngine if engine == "fast" else DenseEngine
    with cls(model, replicas=5, seed=0, batch=memory.engine_batch(run), capture_largest=True) as eng:
        got = _field_bytes(eng)
    assert 0 < got <= memory.engine_bytes(model, run) <= 1.1 * got


def test_a_format_1_file_is_read_and_resumed(tmp_path):
    # format 1 (before checksums) kept the start totals as /summary attributes and had no
    # target or sha256: such a file, cut, resumes to the same result as a run in one go
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*TINY, "--grains", 300, "--out", one) == 0
    assert run_cli(*TINY, "--grains", 300, "--out", cut, "--stop-after-batches", 1) == 130
    with h5py.File(cut, "r+") as f:
        f.attrs["format"] = 1
        st = f["state"]
        for name in TOTAL_FIELDS:
            f["summary"].attrs[f"start_{name}"] = st["start_totals"][name][()]
        del st["start_totals"]
        del st.attrs["target"], st.attrs["sha256"]
    assert run_cli("--resume", "--out", cut, "--quiet") == 0  # to the configured 300 grains
    a, b = read_run(str(one)), read_run(str(cut))
    assert b.attrs["format"] == layout.FORMAT and b.state["target"] == 300
    for k in a.records:
        assert np.array_equal(a.records[k], b.records[k]), k
    assert a.summary["avalanches"] == b.summary["avalanches"]


def test_a_format_2_file_is_read_analysed_and_resumed(tmp_path, capsys):
    # format 2 (before the journal) has format 3's layout; its run was written in place.  Such a
    # file, cut, reads, analyses and resumes to the same result as a run in one go, as format 3
    from taichi_slides import analyze
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*TINY, "--grains", 300, "--out", one) == 0
    assert run_cli(*TINY, "--grains", 300, "--out", cut, "--stop-after-batches", 1) == 130
    with h5py.File(cut, "r+") as f:
        f.attrs["format"] = 2
    d = read_run(str(cut))
    assert d.attrs["format"] == 2 and d.status == "interrupted" and 0 < d.state["recorded"] < 300
    capsys.readouterr()
    assert analyze.main([str(cut), "--json"]) == 0 and json.loads(capsys.readouterr().out)["L"] == 8
    assert run_cli("--resume", "--out", cut, "--quiet") == 0
    a, b = read_run(str(one)), read_run(str(cut))
    assert b.attrs["format"] == layout.FORMAT == 3 and b.state["target"] == 300
    for k in a.records:
        assert np.array_equal(a.records[k], b.records[k]), k
    assert np.array_equal(a.state["heights"], b.state["heights"])
