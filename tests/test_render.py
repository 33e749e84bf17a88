"""Pictures: brick geometry, exact maps, picking avalanches by criteria, movies, pile movies."""
import math
import re

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from taichi_slides import ModelConfig, runtime
from taichi_slides.render import cli, maps, movies
from taichi_slides.engine import FastEngine
from taichi_slides.replay import Criterion, NothingToReplay, find_and_replay

from .conftest import THREADS


@pytest.fixture(autouse=True)
def restore_runtime():
    yield
    runtime.init("cpu", threads=THREADS)  # render's cli.main re-inits Taichi


def test_brick_image_places_odd_rows_half_a_cell_right():
    v = np.array([[1, 2], [3, 4], [5, 6]])
    img = maps.brick_image(v)  # rows of the lattice become columns of the image
    assert img.shape == (5, 3)
    assert img[:, 0].tolist() == [1, 1, 2, 2, 0]   # row 0 (even): pixels 0..3
    assert img[:, 1].tolist() == [0, 3, 3, 4, 4]   # row 1 (odd): shifted by one pixel
    assert img[:, 2].tolist() == [5, 5, 6, 6, 0]


def test_gray_levels_are_one_two_three_and_four_or_more():
    assert maps.toppling_levels(np.array([0, 1, 2, 3, 4, 9])).tolist() == [0, 1, 2, 3, 4, 4]


def test_exact_picture_layout_by_hand_and_read_back(tmp_path):
    count = np.array([[0, 1, 2], [3, 4, 5], [1000, 0, 7]])  # (L=3, W=3)
    img = maps.exact_image(count, block=2)
    assert img.shape == (3 * 2 + 1, 3 * 2) and img.dtype == np.uint16
    # even row 0: j = 2 on top, shifted down by block // 2 = 1 pixel
    assert img[:, 0].tolist() == [65535, 37008, 37008, 51400, 51400, 65535, 65535]
    # odd row 1: no offset; counts >= 4 are stored as count - 4
    assert img[:, 2].tolist() == [1, 1, 0, 0, 20560, 20560, 65535]
    assert img[:, 4].tolist() == [65535, 3, 3, 65535, 65535, 996, 996]
    path = tmp_path / "m.png"
    maps.write_exact_png(count, str(path), block=2)
    with Image.open(path) as im:
        assert im.format == "PNG" and im.mode.startswith("I;16")
    assert np.array_equal(maps.read_exact_png(str(path), block=2), count)
    blurred = img.copy()
    blurred[1, 0] = 40000
    with pytest.raises(ValueError, match="not uniform"):
        maps.decode_exact(blurred, 2)


def test_local_slope_uses_the_lattice_neighbours_open_and_periodic():
    """max(h - h_down) over the two downward neighbours; sinks read 0 (worked by hand)."""
    h = np.array([[1, 0, 0],    # row 0 (even): down neighbours (1, j-1), (1, j)
                  [2, 2, 2],    # row 1 (odd): (2, j), (2, j+1)
                  [9, 0, 9]])   # row 2: the bottom sink below
    open_ = movies.local_slope(h, ModelConfig(L=3, mu0=0.5))
    periodic = movies.local_slope(h, ModelConfig(L=3, mu0=0.5, boundary="periodic"))
    # open: (0, 0) drains to a side sink at j = -1; (1, 2) to one at j = 3
    assert open_.tolist() == [[1, -2, -2], [2, 2, 2], [9, 0, 9]]
    # periodic: (0, 0) sees (1, 2) = 2 instead; (1, 2) sees (2, 0) = 9
    assert periodic.tolist() == [[-1, -2, -2], [2, 2, -7], [9, 0, 9]]


@pytest.mark.parametrize("kind, value", [("min_size", 12), ("min_duration", 6), ("largest_in", 400)])
def test_each_criterion_picks_the_right_grain_and_replays_it_exactly(kind, value):
    cfg = ModelConfig(L=12, W=10, mu0=0.6)
    with FastEngine(cfg, replicas=1, seed=5, batch=128) as ref:
        ref.initialize("random")
        ref.run(300)
        recs = ref.run(1000)
    if kind == "largest_in":
        want = int(np.argmax(recs["size"][0, :value]))
    else:
        field = "size" if kind == "min_size" else "duration"
        want = int(np.flatnonzero(recs[field][0] >= value)[0])
    with FastEngine(cfg, replicas=1, seed=5, batch=128) as fast:
        fast.initialize("random")
        fast.run(300)
        rep = find_and_replay(fast, Criterion(kind, value), limit=1000)
    assert rep.grain == 300 + want
    assert rep.record == {k: int(v[0, want]) for k, v in recs.items()}
    assert len(rep.frames) == rep.record["duration"]
    count = rep.frames[-1][0]
    assert (count > 0).sum() == rep.record["size"] and count.sum() == rep.record["mass"]
    assert sum(int(now.sum()) for _, now in rep.frames) == rep.record["mass"]


def test_a_search_that_finds_nothing_raises():
    with FastEngine(ModelConfig(L=6, mu0=0.6), replicas=1, seed=1, batch=64) as fast:
        fast.initialize("random")
        with pytest.raises(NothingToReplay, match="within the search limit of 200 grains"):
            find_and_replay(fast, Criterion("min_size", 10_000), limit=200)


def gif_frames(path):
    return [np.asarray(f)[:, :, :3] for f in imageio.mimread(path)]


def test_render_by_criterion_writes_the_exact_map_and_a_movie_of_the_same_replay(tmp_path, capsys):
    png, gif, gif3 = tmp_path / "m.png", tmp_path / "m.gif", tmp_path / "m3.gif"
    flags = ["--L", "12", "--width", "10", "--mu0", "0.6", "--transient", "300", "--seed", "5",
             "--min-duration", "6", "--quiet"]
    assert cli.main([*flags, "--png", str(png), "--exact", "--block", "2", "--gif", str(gif)]) == 0
    out = capsys.readouterr().out
    assert "grain index" in out and "(seed 5)" in out
    count = maps.read_exact_png(str(png), block=2)
    D = int(re.search(r"size \d+, duration (\d+),", out).group(1))
    assert D >= 6 and f"size {(count > 0).sum()}," in out and f"mass {count.sum()}," in out
    frames = gif_frames(gif)
    assert len(frames) == D + 1  # one frame per step, then the final map
    scale = movies.movie_scale(12, 10)
    assert np.array_equal(movies.frame_levels(frames[-1], 12, 10, scale), maps.toppling_levels(count))
    # the last step's frame shows the map with that step's topplers in red
    last = movies.frame_levels(frames[-2], 12, 10, scale)
    hot = last == movies.PAL_HOT
    assert hot.any() and np.array_equal(last[~hot], maps.toppling_levels(count)[~hot])
    with Image.open(gif) as im:
        im.seek(1)
        assert im.info["duration"] == 70  # ms per frame at 15 frames per second, in whole 1/100 s
    # --every 3: every third step and the last; the same grain is picked again
    assert cli.main([*flags, "--gif", str(gif3), "--every", "3"]) == 0
    assert len(gif_frames(gif3)) == math.ceil(D / 3) + 1
    # a frame limit cuts the movie short and says so
    assert cli.main([*flags, "--gif", str(tmp_path / "cut.gif"), "--max-frames", "2"]) == 0
    captured = capsys.readouterr()
    assert "cut short" in captured.out and "cut short" in captured.err
    assert len(gif_frames(tmp_path / "cut.gif")) == 3


def flag_form_refusals(tmp_path):
    """(argv, words of the one-line message) of refused flag-form commands; writes tmp_path/old.png."""
    base = ["--L", "6", "--mu0", "0.6", "--transient", "0", "--quiet"]
    existing = tmp_path / "old.png"
    existing.write_bytes(b"keep me")
    return [
        ([*base, "--min-size", "10000", "--search-limit", "300", "--png", str(tmp_path / "a.png"),
          "--gif", str(tmp_path / "a.gif")], "nothing found: no avalanche with size >= 10000 within "
                                             "the search limit of 300 grains"),
        ([*base, "--min-size", "3", "--png", str(existing)], "exists; use --force"),
        ([*base, "--min-size", "3", "--png", str(tmp_path / "no" / "a.png")], "does not exist"),
        ([*base, "--min-size", "3", "--png", str(tmp_path / "a.txt")], "must end in .png"),
        ([*base, "--min-size", "3", "--png", str(tmp_path)], "must end in .png"),
        ([*base, "--min-size", "3", "--largest-in", "5", "--png", str(tmp_path / "a.png")], "give one of"),
        ([*base, "--png", str(tmp_path / "a.png")], "give one of"),
        ([*base, "--min-size", "3"], "--png PATH and/or --gif PATH"),
        ([*base, "--min-size", "0", "--gif", str(tmp_path / "a.gif")], "must be an integer >= 1"),
        ([*base, "--min-size", "3", "--gif", str(tmp_path / "a.gif"), "--every", "0"], "--every"),
        ([*base, "--mu0", "2", "--min-size", "3", "--gif", str(tmp_path / "a.gif")], "mu0"),
        (["--pile", *base, "--grains", "100", "--every", "1", "--max-frames", "10",
          "--gif", str(tmp_path / "p.gif")], "more than --max-frames"),
        ([str(tmp_path / "none.h5"), "--out", str(tmp_path / "x.gif")], "does not exist"),
        (["--pile", *base, "--grains", "50", "--every", "7", "--gif", str(tmp_path / "p.gif")],
         "--grains 50 must be a multiple of --every 7"),
    ]


def test_render_refusals_are_one_line_and_write_nothing(tmp_path, capsys):
    existing = tmp_path / "old.png"
    for argv, message in flag_form_refusals(tmp_path):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.png"]
    assert existing.read_bytes() == b"keep me"


def test_pile_movie_has_one_frame_every_n_grains(tmp_path, capsys):
    gif = tmp_path / "pile.gif"
    assert cli.main(["--pile", "--L", "8", "--mu0", "0.2", "--boundary", "periodic", "--grains", "300",
                        "--every", "50", "--gif", str(gif), "--show", "slope", "--quiet"]) == 0
    assert "6 frames, one every 50 grains" in capsys.readouterr().out
    frames = gif_frames(gif)
    assert len(frames) == 6 and frames[0].shape[1] >= 2 * 8 * movies.movie_scale(8, 8)
    assert cli.main(["--pile", "--L", "8", "--grains", "300", "--every", "50", "--gif", str(gif),
                        "--quiet"]) == 2  # never overwritten without --force
    assert cli.main(["--pile", "--L", "8", "--grains", "100", "--every", "50", "--gif", str(gif),
                        "--quiet", "--force"]) == 0
    assert len(gif_frames(gif)) == 2


def test_movie_scene_stores_frames_that_render_to_a_gif(tmp_path, capsys):
    from taichi_slides import simulate
    from taichi_slides.recorder.reader import read_run
    out = tmp_path / "movie.h5"
    assert simulate.main(["--scene", "movie", "--L", "16", "--grains", "800", "--transient", "200",
                          "--out", str(out), "--quiet"]) == 0
    assert simulate.main(["--resume", "--out", str(out), "--grains", "10"]) == 2  # made in one go
    assert simulate.main(["--L", "16", "--movie", "--record", "size", "--out",
                          str(tmp_path / "x.h5")]) == 2  # frames, not tables
    d = read_run(str(out))
    assert d.records == {} and not d.maps
    rec, count, toppling = d.frames["record"], d.frames["count"], d.frames["toppling"]
    assert count.shape == toppling.shape == (rec["duration"], 16, 16)
    assert (count[-1] > 0).sum() == rec["size"] and count[-1].sum() == rec["mass"]
    assert np.array_equal(np.cumsum(toppling, axis=0), count)  # counts so far = sum of topplers
    assert d.state["grains"][0] == 1000  # transient + the searched grains
    gif = tmp_path / "movie.gif"
    assert cli.main([str(out), "--out", str(gif), "--quiet"]) == 0
    frames = gif_frames(gif)
    assert len(frames) == rec["duration"] + 1
    assert np.array_equal(movies.frame_levels(frames[-1], 16, 16, movies.movie_scale(16, 16)),
                          maps.toppling_levels(count[-1]))
    before = gif.read_bytes()
    assert cli.main([str(out), "--out", str(gif), "--quiet"]) == 2  # no silent overwrite
    assert cli.main([str(out), "--out", str(tmp_path / "none" / "x.gif")]) == 2  # one line, no traceback
    assert "does not exist" in capsys.readouterr().err.strip().splitlines()[-1]
    assert gif.read_bytes() == before


def test_a_128_by_128_avalanche_movie_stays_within_a_few_megabytes(tmp_path):
    """A spreading front over 250 steps (synthetic counts: the encoder, not the engine)."""
    rng = np.random.default_rng(1)
    L = W = 128
    count = np.zeros((L, W), np.int32)
    frames = []
    for t in range(250):
        i = min(L - 1, t // 2)
        width = 1 + t // 3
        j0 = max(0, W // 2 - width // 2)
        active = np.zeros((L, W), bool)
        active[i, j0:j0 + width] = rng.random(min(width, W - j0)) < 0.7
        active[max(0, i - 3):i, j0:j0 + width] |= rng.random((min(3, i), min(width, W - j0))) < 0.2
        count = count + active
        frames.append((count.copy(), active))
    images, cut = movies.avalanche_movie(frames, "synthetic", max_frames=1000)
    assert not cut and len(images) == 251
    path = tmp_path / "big.gif"
    movies.avalanche_gif(images, str(path), fps=15)
    assert path.stat().st_size < 3_000_000


def test_pile_strip_shows_the_largest_J_under_each_pixel():
    J = np.array([0, 1, 0, 5, 2, 0, 0, 0, 3, 3])
    top, edges = movies.strip_max(J, 2)
    assert top.tolist() == [5, 3] and edges.tolist() == [0, 5, 10]
    assert movies.pile_scale(np.zeros((3, 4, 4))) == 2          # at least 2
    f = np.zeros((1, 100, 100))
    f[0, :3, :] = 6                                              # 0.3 % of the sites at 6
    assert movies.pile_scale(f) == 6


def test_pile_frames_scale_colours_to_the_data_and_keep_discharges_tall():
    """Palette frames, hand-checked: a site at vmax or above takes the top colour, one at 0
    the bottom; the strip pixel holding the single largest J is the full strip height, one
    whose largest J is half of it half the height, however many quiet grains share it."""
    L = W = 8
    fields = np.zeros((2, L, W))
    fields[:, 0, 0] = 9          # above vmax: clipped to the top colour
    fields[:, 3, 3] = 2
    J = np.ones(4000, np.int64)
    J[100] = 400                 # the discharge
    J[3000] = 200                # half of it
    frames = movies.pile_movie(fields, np.array([2000, 4000]), J, "local slope max(h - h_down)", 4, "t")
    f = frames[-1]
    scale = movies.movie_scale(L, W)
    lat = f[movies.HEADER_PX:movies.HEADER_PX + (2 * W + 1) * scale,
            movies.MARGIN_PX:movies.MARGIN_PX + 2 * L * scale]
    levels = set(np.unique(lat).tolist())
    assert {16, 16 + movies.PILE_LEVELS - 1, 16 + round(2 / 4 * (movies.PILE_LEVELS - 1))} <= levels
    strip_w = f.shape[1] - 2 * movies.MARGIN_PX
    top, edges = movies.strip_max(J, strip_w)
    top_row = movies.HEADER_PX + (2 * W + 1) * scale + movies.PILE_LEGEND_PX + 16
    strip = f[top_row:top_row + movies.PILE_STRIP_PX, movies.MARGIN_PX:movies.MARGIN_PX + strip_w]
    bars = (strip == 2).sum(axis=0)
    x_big, x_half = np.searchsorted(edges, 100, "right") - 1, np.searchsorted(edges, 3000, "right") - 1
    assert bars[x_big] == movies.PILE_STRIP_PX - 1       # the strip's full height
    assert bars[x_half] == round(200 / 400 * (movies.PILE_STRIP_PX - 1))
    quiet = [x for x in range(strip_w) if x not in (x_big, x_half, strip_w - 1)]
    assert set(bars[quiet].tolist()) == {round(1 / 400 * (movies.PILE_STRIP_PX - 1))}
