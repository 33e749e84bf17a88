"""render RUN.h5 --min-size N | --min-duration T | --largest-in K [--replica R]: an avalanche
searched from a run file's final state, with its model and seed; the file never changes.
And every refusal of render names only flags render has; each command it suggests runs."""
import re
import shlex

import h5py
import pytest

from taichi_slides import runtime, simulate
from taichi_slides.recorder.reader import read_run
from taichi_slides.render import cli, maps

from .cli_helpers import digest
from .conftest import THREADS
from .test_render import flag_form_refusals

MODEL = ["--L", "16", "--mu0", "0.6"]
SEED = 7
RECORD_LINE = re.compile(r"^render: grain index .*$", re.M)
SUGGESTED = re.compile(r"python -m taichi_slides\.render (.*)$")


@pytest.fixture(autouse=True)
def restore_runtime():
    yield
    runtime.init("cpu", threads=THREADS)  # render and simulate re-init Taichi


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Small run files: one replica, two replicas, and one interrupted in its transient."""
    folder = tmp_path_factory.mktemp("runs")
    made = {}
    for name, extra in (("one", ["--replicas", "1"]), ("two", ["--replicas", "2"])):
        made[name] = str(folder / f"{name}.h5")
        assert simulate.main([*MODEL, "--grains", "2000", "--transient", "300", "--seed", str(SEED),
                              *extra, "--out", made[name], "--quiet"]) == 0
    made["cut"] = str(folder / "cut.h5")
    assert simulate.main([*MODEL, "--grains", "500", "--transient", "auto", "--init", "random",
                          "--replicas", "1", "--seed", str(SEED), "--out", made["cut"], "--quiet",
                          "--stop-after-batches", "0"]) == 130
    runtime.init("cpu", threads=THREADS)
    return made


def rendered(capsys, argv):
    assert cli.main([*argv, "--quiet"]) == 0, capsys.readouterr().err
    return capsys.readouterr()


def test_a_run_file_first_finds_what_init_finds_with_the_files_model_and_seed(runs, tmp_path, capsys):
    """The same avalanche (record and exact map) as `--init RUN.h5` with the file's model flags,
    its seed and no transient, given by hand; replica 0 by default; the file is unchanged."""
    before = digest(runs["one"])
    a, b, c = (str(tmp_path / f"{k}.png") for k in "abc")
    got = rendered(capsys, [runs["one"], "--min-size", "40", "--png", a, "--exact", "--block", "2"])
    want = rendered(capsys, ["--init", runs["one"], *MODEL, "--seed", str(SEED), "--transient", "0",
                             "--min-size", "40", "--png", b, "--exact", "--block", "2"])
    line = RECORD_LINE.search(got.out).group(0)
    assert line == RECORD_LINE.search(want.out).group(0) and f"(seed {SEED})" in line
    count = maps.read_exact_png(a, block=2)
    assert (count > 0).sum() >= 40 and (maps.read_exact_png(b, block=2) == count).all()
    assert f"size {(count > 0).sum()}," in line and f"mass {count.sum()}," in line
    state = read_run(runs["one"], records=False).state
    assert f"replica 0 of 1: its final state after {int(state['grains'][0]):,} grains" in got.out
    assert int(re.search(r"grain index (\d+)", line).group(1)) >= state["grains"][0]  # a search afresh
    rendered(capsys, [runs["one"], "--replica", "0", "--min-size", "40", "--png", c, "--exact",
                      "--block", "2"])
    assert (maps.read_exact_png(c, block=2) == count).all()
    assert digest(runs["one"]) == before


def test_replica_picks_the_state_it_starts_from_and_every_criterion_works(runs, tmp_path, capsys):
    before = digest(runs["two"])
    state = read_run(runs["two"], records=False).state
    for r in (0, 1):
        out = rendered(capsys, [runs["two"], "--replica", str(r), "--largest-in", "300",
                                "--gif", str(tmp_path / f"r{r}.gif")]).out
        assert f"replica {r} of 2: its final state after {int(state['grains'][r]):,} grains" in out
        assert "the largest of 300 grains" in out
    out = rendered(capsys, [runs["two"], "--min-duration", "5", "--png", str(tmp_path / "d.png")]).out
    assert int(re.search(r"duration (\d+),", RECORD_LINE.search(out).group(0)).group(1)) >= 5
    assert digest(runs["two"]) == before


def test_a_file_interrupted_in_its_transient_is_taken_with_a_warning(runs, tmp_path, capsys):
    assert not read_run(runs["cut"], records=False).state["transient_done"]
    got = rendered(capsys, [runs["cut"], "--largest-in", "500", "--png", str(tmp_path / "c.png")])
    assert "interrupted in its transient" in got.err and RECORD_LINE.search(got.out)


def file_form_refusals(runs, tmp_path):
    """(argv, words of the one-line message) of refused `render RUN.h5 ...` commands."""
    running = str(tmp_path / "running.h5")
    with open(runs["one"], "rb") as src, open(running, "wb") as dst:
        dst.write(src.read())
    with h5py.File(running, "r+") as f:
        f.attrs["status"] = "running"  # as a killed run's NAME.partial-PID, renamed
    png = ["--png", str(tmp_path / "x.png")]
    one, two = runs["one"], runs["two"]
    return [
        ([one], "holds neither frames nor maps; to film an avalanche from its final state: "
                f"python -m taichi_slides.render {one} --largest-in 10000 --gif "),
        ([one, "--out", str(tmp_path / "y.png")], "--png " + str(tmp_path / "y.png")),
        ([running, "--min-size", "5", *png], "status 'running'"),
        ([two, "--replica", "2", "--min-size", "5", *png], "--replica must be in 0 .. 1"),
        ([two, "--replica", "-1", "--min-size", "5", *png], "--replica must be in 0 .. 1"),
        ([one, "--mu0", "0.3", "--min-size", "5", *png], "--mu0: with a run file first, the file decides"),
        ([one, "--seed=3", "--min-size", "5", *png], "--seed: with a run file first"),
        ([one, "--transient", "0", "--min-size", "5", *png], "--transient: with a run file first"),
        ([one, "--min-size", "5", "--out", str(tmp_path / "z.png")], "--out names the picture of stored"),
        ([one, "--min-size", "5"], "give --png PATH and/or --gif PATH"),
        ([one, "--min-size", "5", "--largest-in", "9", *png], "give one of"),
        ([one, "--min-size", "5", "--exact", "--gif", str(tmp_path / "x.gif")], "--exact makes the --png"),
        ([one, *png], "--png is for an avalanche searched from the file"),
        ([one, "--replica", "1"], "--replica is for an avalanche searched from the file"),
        ([one, "--min-size", "0", *png], "--min-size must be an integer >= 1"),
        ([one, "--pile"], "unrecognized arguments: --pile"),
        (["--init", two, *MODEL, "--min-size", "50", *png], f"--init: {two} holds 2 replicas, and render "
         f"starts from one"),
    ]


def test_run_file_refusals_are_one_line_and_leave_everything_as_it_was(runs, tmp_path, capsys):
    cases = file_form_refusals(runs, tmp_path)
    before = {p: digest(p) for p in runs.values()}
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["running.h5"]
    assert {p: digest(p) for p in runs.values()} == before


def test_every_flag_a_refusal_names_is_renders_and_each_suggested_command_runs(runs, tmp_path, capsys):
    """Over the refusals of both forms: a flag named in a message is one of render's, and a
    whole command suggested (`python -m taichi_slides.render ...`) runs and writes its picture."""
    flags = {s for p in (cli.build_parser(), cli.build_file_parser()) for a in p._actions
             for s in a.option_strings}
    (tmp_path / "flags").mkdir()
    (tmp_path / "file").mkdir()
    cases = flag_form_refusals(tmp_path / "flags") + file_form_refusals(runs, tmp_path / "file")
    suggested = []
    for argv, _ in cases:
        assert cli.main(argv) == 2, argv
        message = capsys.readouterr().err.strip()
        named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", message))
        assert named <= flags, (message, named - flags)
        found = SUGGESTED.search(message)
        if found:
            suggested.append(shlex.split(found.group(1)))
    assert len(suggested) == 3  # neither frames nor maps (twice: --gif, --png), --init of two replicas
    for argv in suggested:
        rendered(capsys, argv)
        picture = argv[argv.index("--png" if "--png" in argv else "--gif") + 1]
        with open(picture, "rb") as fh:
            assert fh.read(4) in (b"\x89PNG", b"GIF8")
