"""SLURM job arrays (`sweep --slurm`, `taichi_slides.slurm`), tested without a cluster: the
array's tasks run as local processes with the environment SLURM gives them
(SLURM_ARRAY_TASK_ID, SLURM_ARRAY_JOB_ID, SLURM_JOB_ID, SLURM_CPUS_PER_TASK, SLURMD_NODENAME),
the batch script itself run by bash with a fake `scontrol` (and `sbatch`) on PATH."""
import glob
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from taichi_slides import memory, simulate, slurm, slurm_task, sweep as sw
from taichi_slides.recorder.claim import OutputClaim, host_name
from taichi_slides.recorder.journal import NoCheckpoint, open_checkpoint
from taichi_slides.recorder.reader import read_run
from taichi_slides.recorder.errors import RunFileError

from .test_writer_process import same_contents

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["--L", "12", "--grains", "200", "--transient", "0", "--replicas", "1"]


def fake_bin(tmp_path, *names):
    """A folder of fake SLURM commands: each records its arguments in NAME.log (one line per
    call) and prints `4242` (sbatch --parsable's answer: the job id)."""
    b = tmp_path / "bin"
    b.mkdir(exist_ok=True)
    for name in names:
        (b / name).write_text(f'#!/bin/sh\necho "$@" >> "{b / name}.log"\necho 4242\n')
        (b / name).chmod(0o755)
    return b


def prepare(monkeypatch, tmp_path, argv, *fakes):
    """sweep --slurm in this process, with PATH holding only the fake commands named (and
    the fakes of earlier calls) while it runs."""
    with monkeypatch.context() as m:
        m.setenv("PATH", str(fake_bin(tmp_path, *fakes)))
        return sw.main(argv)


def task_env(tmp_path, index, job="77", node="node-a", attempt=0):
    env = dict(os.environ, SLURM_ARRAY_TASK_ID=str(index), SLURM_ARRAY_JOB_ID=job,
               SLURM_JOB_ID=str(int(job) + 1 + index), SLURM_CPUS_PER_TASK="1", SLURMD_NODENAME=node,
               SLURM_RESTART_COUNT=str(attempt))
    env["PATH"] = f"{fake_bin(tmp_path, 'scontrol')}{os.pathsep}{env['PATH']}"
    return env


def start_script(tmp_path, d, index, log, **kw):
    """The batch script as SLURM starts it: bash, in a process group of its own (the job)."""
    return subprocess.Popen(["bash", str(d / "slurm" / "sweep.sbatch")], env=task_env(tmp_path, index, **kw),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)


def journal_recorded(path):
    """Grains recorded by the newest complete checkpoint of a journal beside `path`, or 0."""
    best = 0
    for j in glob.glob(str(path) + ".partial-*"):
        try:
            with open_checkpoint(j, scan=False) as cp:
                best = max(best, cp.recorded)
        except (NoCheckpoint, RunFileError, OSError):
            pass
    return best


def wait_for(cond, proc, what, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the task ended (exit {proc.returncode}) before {what}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def gone(pid):
    """Has every thread of process `pid` exited (its files closed, its locks dropped)?  A zombie
    leader can outlive its other threads' exit for a moment: each thread is looked at."""
    try:
        threads = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return True
    for t in threads:
        try:
            with open(f"/proc/{pid}/task/{t}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X"):
                    return False
        except FileNotFoundError:
            pass
    return True


def entry(d, index):
    return json.loads((d / "slurm" / "entries" / f"{index}.json").read_text())


def index_points(d):
    return {p["label"]: p for p in json.loads((d / "index.json").read_text())["points"]}


# --- options, script, submission -------------------------------------------------------------

def test_bad_slurm_options_are_refused_in_one_line_before_anything_is_written(tmp_path, capsys):
    d = tmp_path / "s"
    base = ["--set", "mu0=0.5", "--dir", str(d), *SMALL]
    cases = [
        (["--slurm", "--walltime", "1:75:00"], "--walltime: must be HH:MM:SS or D-HH:MM:SS"),
        (["--slurm", "--walltime", "1-24:00:00"], "--walltime: must be HH:MM:SS or D-HH:MM:SS"),
        (["--slurm", "--walltime", "90"], "--walltime: must be HH:MM:SS or D-HH:MM:SS"),
        (["--slurm", "--walltime", "00:00:00"], "more than 0"),
        (["--slurm", "--walltime", "00:01:00"], "--walltime: must be longer than the signal lead (120 s"),
        (["--slurm", "--cpus-per-task", "0"], "--cpus-per-task: must be an integer >= 1, got 0"),
        (["--slurm", "--cpus-per-task", "two"], "--cpus-per-task: must be an integer >= 1, got 'two'"),
        (["--slurm", "--array-cap", "-1"], "--array-cap: must be an integer >= 1, got -1"),
        (["--slurm", "--signal-lead", "0"], "--signal-lead: must be an integer in [1, 65535], got 0"),
        (["--slurm", "--walltime", "01:00:00", "--signal-lead", "3600"],
         "--signal-lead: must be an integer in [1, 3599], got 3600"),
        (["--slurm", "--mem", "0"], "--mem: must be a size of at least 1M"),
        (["--slurm", "--mem", "8X"], "--mem: must be a size of at least 1M"),
        (["--slurm", "--partition", "a b"], "--partition: must be a partition name"),
        (["--partition", "short"], "--partition: applies only with --slurm"),
        (["--walltime", "01:00:00"], "--walltime: applies only with --slurm"),
        (["--slurm", "--scheduler", "tcp://127.0.0.1:1"], "--slurm: runs its points as array tasks; drop --scheduler"),
        (["--slurm", "--workers", "2"], "drop --workers"),
        (["--task-index", "3"], "--task-index: applies only with --task"),
    ]
    for more, message in cases:
        assert sw.main([*base, *more]) == 2, more
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (more, err)
        assert not d.exists(), more
    for argv, message in ([["--status", str(d), "--set", "mu0=1"], "--status DIR takes no spec"],
                          [["--task", str(d), "--task-index", "x"], "--task-index: must be an integer >= 0"],
                          [["--status", str(d)], "holds no sweep"]):
        assert sw.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert not d.exists()


def test_the_batch_script_and_its_submission(tmp_path, monkeypatch, capsys):
    d = tmp_path / "s"
    argv = ["--scene", "fig6", "--set", "mu0=0.5,0.7,2.0", "--dir", str(d), *SMALL, "--slurm",
            "--partition", "short", "--walltime", "0-02:00:00", "--cpus-per-task", "4", "--array-cap", "2",
            "--signal-lead", "300"]
    # no sbatch on PATH: everything written, the exact command printed; the bad point failed
    assert prepare(monkeypatch, tmp_path, argv) == 1
    out, err = capsys.readouterr()
    script = d / "slurm" / "sweep.sbatch"
    assert f"sweep: sbatch is not on PATH; submit the array with: sbatch {script}" in out.splitlines()
    assert "3 points: 0 done, 1 failed, 0 running in earlier tasks; 2 to run as array indices 0-1" in out
    assert err.strip() == "sweep: 1 failed (not in the array): mu0-2.0: mu0 must be in [0, 1], got 2.0"
    text = script.read_text()
    lines = text.splitlines()
    [p] = sw.make_points(str(d), "fig6", SMALL, ["mu0=0.7"])
    plan = sw.resolve(p, str(d))
    mem = slurm.task_mem_mib(memory.estimate_bytes(plan.model, plan.run))
    assert mem == math.ceil(memory.estimate_bytes(plan.model, plan.run) * 1.25 / 2**20) + 1024
    for want in ["#!/bin/bash", "#SBATCH --array=0-1%2", "#SBATCH --partition=short",
                 "#SBATCH --time=0-02:00:00", "#SBATCH --cpus-per-task=4", f"#SBATCH --mem={mem}M",
                 "#SBATCH --signal=B:TERM@300", "#SBATCH --requeue", "#SBATCH --open-mode=append",
                 f"#SBATCH --output={d}/slurm/logs/%A_%a.out", f"#SBATCH --chdir={os.getcwd()}",
                 "trap on_term TERM", '    kill -TERM "$child" 2>/dev/null', '    wait "$child"',
                 '           scontrol requeue "$task" ;;',
                 'task="${SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}${SLURM_ARRAY_JOB_ID:+_$SLURM_ARRAY_TASK_ID}"',
                 f"{sys.executable} -m taichi_slides.sweep --task {d} &", 'wait "$child"']:
        assert want in lines, (want, text)
    assert lines.index("trap on_term TERM") < lines.index(f"{sys.executable} -m taichi_slides.sweep --task {d} &")
    assert "        0|1|2) ;;   # done, failed for good, or left to another task" in lines
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    manifest = json.loads((d / "slurm" / "points.json").read_text())
    assert {i: t["label"] for i, t in manifest["tasks"].items()} == {"0": "mu0-0.5", "1": "mu0-0.7"}
    assert manifest["tasks"]["1"]["file"] == os.path.basename(p.file)
    assert [r["index"] for r in manifest["points"]] == [0, 1, None]
    # --status: pending, pending, failed (the index merged)
    assert sw.main(["--status", str(d)]) == 0
    status = capsys.readouterr().out.splitlines()
    assert status[0].endswith("3 points: 0 done, 0 running, 1 failed, 2 pending"), status
    assert [ln.split()[0] for ln in status[1:]] == ["pending", "pending", "failed"]
    assert {k: v["status"] for k, v in index_points(d).items()} == \
        {"mu0-0.5": "pending", "mu0-0.7": "pending", "mu0-2.0": "failed"}

    # one point done meanwhile: it gets no index; a fake sbatch on PATH is called, --mem overrides
    try:
        assert simulate.main([*p.argv, "--out", p.file, "--quiet", "--threads", "1"]) == 0
    finally:
        from taichi_slides import runtime
        from .conftest import THREADS
        runtime.init("cpu", threads=THREADS)
    argv2 = ["--scene", "fig6", "--set", "mu0=0.5,0.7", "--dir", str(d), *SMALL, "--slurm", "--mem", "8G"]
    fake_bin(tmp_path, "sbatch")
    with open(tmp_path / "bin" / "sbatch", "a") as fh:   # what the manifest holds when sbatch runs
        fh.write(f"{sys.executable} -c \"import json; print(json.dumps(json.load(open('{d}/slurm/points.json'))"
                 f"['arrays'][-1]))\" > {tmp_path}/bin/manifest.log\n")
    assert prepare(monkeypatch, tmp_path, argv2) == 0
    at_submit = json.loads((tmp_path / "bin" / "manifest.log").read_text())
    assert at_submit["indices"] == "0" and at_submit["job"] is None   # written before sbatch ran
    out = capsys.readouterr().out
    assert "2 points: 1 done, 0 failed, 0 running in earlier tasks; 1 to run as array indices 0" in out
    assert f"sweep: submitted job array 4242 (1 tasks); follow it with: python -m taichi_slides.sweep " \
           f"--status {d}" in out
    assert (tmp_path / "bin" / "sbatch.log").read_text() == f"--parsable {script}\n"
    text = script.read_text()
    assert "#SBATCH --array=0\n" in text and "#SBATCH --mem=8192M\n" in text and "--partition" not in text
    manifest = json.loads((d / "slurm" / "points.json").read_text())
    assert manifest["arrays"][-1]["job"] == "4242" and manifest["arrays"][-1]["indices"] == "0"
    assert json.loads((d / "index.json").read_text())["sweep"]["slurm"]["jobs"] == ["4242"]
    assert index_points(d)["mu0-0.7"]["status"] == "done"
    # nothing left to run: nothing submitted
    assert prepare(monkeypatch, tmp_path, ["--scene", "fig6", "--set", "mu0=0.7", "--dir", str(d), *SMALL,
                                           "--slurm"], "sbatch") == 0
    assert "1 points: 1 done, 0 failed, 0 running in earlier tasks; nothing to submit" in capsys.readouterr().out
    assert (tmp_path / "bin" / "sbatch.log").read_text().count("\n") == 1


# --- tasks --------------------------------------------------------------------------------------

LONG = ["--L", "16", "--mu0", "0.6", "--grains", "6000000", "--transient", "0", "--replicas", "1",
        "--record", "size,outflow_bottom"]


def test_a_task_stopped_at_its_walltime_requeues_and_a_killed_one_is_adopted_on_another_node(
        tmp_path, monkeypatch, capsys):
    """SIGTERM to the batch shell (as --signal=B:TERM@LEAD sends it): the trap passes it on,
    the point stops at a checkpoint, the task is requeued.  The requeued task is SIGKILLed
    with its whole job mid-point; its partial, renamed as a partial of another node, is not
    adopted while a run holds the claim, and is adopted by the next task when nobody does.
    The point ends identical to a direct run."""
    d = tmp_path / "s"
    assert prepare(monkeypatch, tmp_path, ["--set", "seed=5", "--dir", str(d), *LONG, "--slurm"]) == 0
    capsys.readouterr()
    t = json.loads((d / "slurm" / "points.json").read_text())["tasks"]["0"]
    out = d / t["file"]

    # leg 1: SIGTERM at the "walltime", once a checkpoint holds records
    with open(tmp_path / "leg1.log", "w") as log:
        proc = start_script(tmp_path, d, 0, log)
        try:
            wait_for(lambda: journal_recorded(out) > 0, proc, "a checkpoint with records")
            os.kill(proc.pid, signal.SIGTERM)   # the batch shell only
            assert proc.wait(timeout=120) == slurm.REQUEUE_STATUS, (tmp_path / "leg1.log").read_text()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    log1 = (tmp_path / "leg1.log").read_text()
    assert (tmp_path / "bin" / "scontrol.log").read_text() == "requeue 77_0\n", log1
    assert "sweep task 77_0: stopped before its point was done (exit 75); requeued" in log1
    e = entry(d, 0)
    assert e["status"] == "pending" and "stopped by SIGTERM (77_0 on node-a)" in e["note"], e
    first = read_run(str(out), records=False)
    n1 = int(first.state["recorded"])
    assert first.status == "interrupted" and 0 < n1 < 6_000_000
    assert index_points(d)["seed-5"]["status"] == "pending"

    # leg 2, the requeued task on another node: SIGKILL to the whole job past a checkpoint
    with open(tmp_path / "leg2.log", "w") as log:
        proc = start_script(tmp_path, d, 0, log, node="node-b", attempt=1)
        try:
            wait_for(lambda: journal_recorded(out) > n1, proc, "a checkpoint past the first leg")
            wait_for(lambda: entry(d, 0)["status"] == "running", proc, "the running entry")
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    partials = glob.glob(str(out) + ".partial-*")
    assert len(partials) == 1 and f".partial-{host_name()}-" in partials[0], partials
    e = entry(d, 0)
    assert e["status"] == "running" and e["node"] == "node-b" and e["attempt"] == 1
    for pid in (e["pid"], int(partials[0].rsplit("-", 1)[1])):   # the task and simulate, gone
        wait_for(lambda: gone(pid), None, f"pid {pid} to end")
    # --status: running while its heartbeat is fresh; once stale, pending with the reason
    assert sw.main(["--status", str(d)]) == 0
    assert capsys.readouterr().out.splitlines()[1].split()[0] == "running"
    old = time.time() - 2 * slurm.STALE_SECONDS
    os.utime(d / "slurm" / "entries" / "0.json", (old, old))
    assert sw.main(["--status", str(d)]) == 0
    line = capsys.readouterr().out.splitlines()[1]
    assert line.split()[0] == "pending" and "(77_0 on node-b) ended without a word" in line, line

    # the partial, as if node-b wrote it: not adopted while a run holds the claim
    elsewhere = partials[0].replace(f".partial-{host_name()}-", ".partial-node-b-")
    os.rename(partials[0], elsewhere)
    p = sw.Point(t["label"], t["grid"], t["argv"], t["extra"], config=t["config"], file=str(out))
    with OutputClaim(str(out)):
        assert sw.adopt_partial(p) is None
    assert os.path.exists(elsewhere)

    # leg 3 on a third node: adopts node-b's partial (nobody holds the claim) and finishes
    with open(tmp_path / "leg3.log", "w") as log:
        proc = start_script(tmp_path, d, 0, log, node="node-c", attempt=2)
        assert proc.wait(timeout=300) == 0, (tmp_path / "leg3.log").read_text()
    log3 = (tmp_path / "leg3.log").read_text()
    assert f"adopted {os.path.basename(elsewhere)}, left by a killed run" in log3, log3
    assert "sweep: task 0 (seed-5): done in" in log3 and "on node-c" in log3
    assert glob.glob(str(out) + ".partial-*") == []
    assert (tmp_path / "bin" / "scontrol.log").read_text() == "requeue 77_0\n"  # no second requeue
    got = read_run(str(out), records=False)
    legs = json.loads(got.attrs["legs"])
    assert got.status == "complete" and len(legs) == 3 and [leg["resume"] for leg in legs] == [False, True, True]
    assert int(got.state["recorded"]) == 6_000_000
    e = entry(d, 0)
    assert e["status"] == "done" and e["node"] == "node-c" and e["exit_status"] == 0
    assert index_points(d)["seed-5"]["status"] == "done"
    # identical to a direct run of the point
    direct = tmp_path / "direct.h5"
    subprocess.run([sys.executable, "-m", "taichi_slides.simulate", *t["argv"], "--out", str(direct),
                    "--quiet", "--threads", "1"], check=True, capture_output=True, cwd=REPO)
    same_contents(out, direct, config=False)


def test_two_tasks_racing_for_one_point_one_runs_and_the_other_refuses(tmp_path, monkeypatch, capsys):
    d = tmp_path / "s"
    assert prepare(monkeypatch, tmp_path, ["--set", "seed=9", "--dir", str(d), "--L", "12", "--grains",
                                           "20000", "--transient", "0", "--replicas", "1", "--slurm"]) == 0
    capsys.readouterr()
    t = json.loads((d / "slurm" / "points.json").read_text())["tasks"]["0"]
    cmd = [sys.executable, "-m", "taichi_slides.sweep", "--task", str(d)]
    # a run outside the sweep holds the point's file: the task leaves it, in one line
    with OutputClaim(str(d / t["file"])):
        r = subprocess.run(cmd, env=task_env(tmp_path, 0), capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"sweep: task 0 (seed-9): {d / t['file']} is being written by another run (pid {os.getpid()}); "
        "this task leaves it to that run"], r.stderr
    assert not (d / "slurm" / "entries" / "0.json").exists()
    # two tasks of index 0 at once (a requeue racing its old task, or a task run twice)
    logs = [open(tmp_path / f"race{k}.log", "w+") for k in range(2)]
    procs = [subprocess.Popen(cmd, env=task_env(tmp_path, 0, node=f"node-{k}"), stdout=logs[k],
                              stderr=subprocess.STDOUT, cwd=REPO) for k in range(2)]
    seen = set()
    try:
        while any(p.poll() is None for p in procs):
            try:
                seen.update(line.split()[0] for line in slurm_task.status_text(str(d)).splitlines()[1:])
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    codes = sorted(p.wait() for p in procs)
    texts = []
    for f in logs:
        f.seek(0)
        texts.append(f.read())
        f.close()
    assert codes == [0, 2], texts
    loser = texts[[p.returncode for p in procs].index(2)].strip().splitlines()
    assert len(loser) == 1 and loser[0].startswith("sweep: task 0 (seed-9): another task is running this "
                                                   "point (pid ") and "this one leaves it to that task" in loser[0]
    assert "running" in seen, seen
    assert read_run(str(d / t["file"]), records=False).status == "complete"
    assert entry(d, 0)["status"] == "done" and index_points(d)["seed-9"]["status"] == "done"
    assert sw.main(["--status", str(d)]) == 0
    assert capsys.readouterr().out.splitlines()[0].endswith("1 points: 1 done, 0 running, 0 failed, 0 pending")


WRITER = """
import sys, time
from taichi_slides import slurm
d, k, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
for rep in range(15):
    for i in range(n):
        if i % 3 == k % 3:
            status = "failed" if rep == 14 else "running"
            slurm.write_entry(d, i, {"index": i, "label": "", "status": status, "error": f"error {i} {rep}",
                                     "note": None, "host": "node-%d" % k, "job": "9_%d" % i, "pid": 1})
    slurm.merge(d)
"""


def test_the_index_is_merged_from_concurrent_entries(tmp_path, monkeypatch, capsys):
    """Tasks ending at once each write their own entry and merge the index: every read of
    index.json is whole, the last merge holds every entry, no temporary file is left."""
    d = tmp_path / "s"
    assert prepare(monkeypatch, tmp_path, ["--set", "seed=1,2,3,4,5,6", "--dir", str(d), *SMALL,
                                           "--slurm"]) == 0
    capsys.readouterr()
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(d), str(k), "6"], cwd=REPO) for k in range(3)]
    reads = 0
    while any(p.poll() is None for p in procs):
        data = json.loads((d / "index.json").read_text())   # never torn
        assert len(data["points"]) == 6
        reads += 1
        time.sleep(0.01)
    assert [p.wait() for p in procs] == [0, 0, 0] and reads > 0
    slurm.merge(str(d))
    pts = json.loads((d / "index.json").read_text())["points"]
    assert [(p["status"], p["error"]) for p in pts] == [("failed", f"error {i} 14") for i in range(6)]
    assert json.loads((d / "index.json").read_text())["sweep"]["counts"]["failed"] == 6
    leftovers = [n for n in os.listdir(d) + os.listdir(d / "slurm" / "entries") if ".tmp-" in n]
    assert leftovers == []


def test_reproduce_campaigns_send_their_sweeps_to_a_job_array(tmp_path, monkeypatch, capsys):
    """scripts/reproduce.py --slurm: the campaign's runs go to one array (the same files and
    hashes as its local sweep), and the command ends saying how to go on."""
    from taichi_slides.paper import asymptotics, campaign, cli
    runs = tmp_path / "runs"
    with monkeypatch.context() as m:
        m.setenv("PATH", str(fake_bin(tmp_path)))
        assert cli.main(["--asymptotics", "--smoke", "--runs", str(runs), "--quiet", "--slurm",
                         "--cpus-per-task", "2", "--walltime", "00:30:00"]) == 0
    out = capsys.readouterr().out
    want = asymptotics.asymptotics_points("smoke")
    assert f"{len(want)} points: 0 done, 0 failed, 0 running in earlier tasks; {len(want)} to run as array " \
           f"indices 0-{len(want) - 1}" in out
    assert f"submit the array with: sbatch {runs / 'slurm' / 'sweep.sbatch'}" in out
    assert "reproduce: the campaign goes on when the same command runs again once the array has finished" in out
    assert campaign.SLURM is None
    manifest = json.loads((runs / "slurm" / "points.json").read_text())
    assert [t["label"] for t in manifest["tasks"].values()] == [p.label for p in want]
    assert manifest["header"]["by"] == "taichi_slides.paper.asymptotics"
    assert "#SBATCH --cpus-per-task=2" in (runs / "slurm" / "sweep.sbatch").read_text()
    with pytest.raises(SystemExit) as exc:
        cli.main(["--asymptotics", "--smoke", "--runs", str(runs), "--slurm", "--cpus-per-task", "0"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip() == "reproduce.py: error: --cpus-per-task: must be an integer >= 1, got 0"
