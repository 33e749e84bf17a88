"""Pictures: the brick-lattice image, Fig. 1 gray levels, movie frames and the replay."""
import imageio.v2 as imageio
import numpy as np

from taichi_slides import ModelConfig
from taichi_slides.render import (brick_image, frame_rgb, save_figure, toppling_levels,
                                  toppling_map_figure, write_gif)
from taichi_slides.replay import largest_avalanche_frames


def test_brick_image_places_odd_rows_half_a_cell_right():
    v = np.array([[1, 2], [3, 4], [5, 6]])
    img = brick_image(v)  # rows of the lattice become columns of the image
    assert img.shape == (5, 3)
    assert img[:, 0].tolist() == [1, 1, 2, 2, 0]   # row 0 (even): pixels 0..3
    assert img[:, 1].tolist() == [0, 3, 3, 4, 4]   # row 1 (odd): shifted by one pixel
    assert img[:, 2].tolist() == [5, 5, 6, 6, 0]


def test_gray_levels_are_one_two_three_and_four_or_more():
    assert toppling_levels(np.array([0, 1, 2, 3, 4, 9])).tolist() == [0, 1, 2, 3, 4, 4]


def test_toppling_map_png(tmp_path):
    count = np.zeros((12, 8), int)
    count[3:6, 2:5] = [[1, 2, 3], [4, 5, 1], [0, 1, 2]]
    path = tmp_path / "map.png"
    save_figure(toppling_map_figure(count, title="test"), str(path))
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_replayed_avalanche_is_the_one_found_and_makes_a_gif(tmp_path):
    cfg = ModelConfig(L=20, W=16, mu0=0.6)
    frames, record, grain = largest_avalanche_frames(cfg, seed=3, transient=500, search=800)
    assert record["size"] > 0 and len(frames) == record["duration"]
    last_count, _ = frames[-1]
    assert (last_count > 0).sum() == record["size"] and last_count.sum() == record["mass"]
    assert sum(int(now.sum()) for _, now in frames) == record["mass"]  # topplers per step add up
    images = [frame_rgb(c, now) for c, now in frames]
    assert images[0].shape == (3 * (2 * 16 + 1), 6 * 20, 3)
    path = tmp_path / "a.gif"
    write_gif(images, str(path), fps=10)
    assert len(imageio.mimread(path)) == len(images)
    from PIL import Image
    with Image.open(path) as gif:
        gif.seek(1)
        assert gif.info["duration"] == 100  # milliseconds per frame at 10 frames per second


def test_movie_scene_stores_frames_that_render_to_a_gif(tmp_path, capsys):
    from taichi_slides import render, runtime, simulate
    from taichi_slides.recorder import read_run

    from .conftest import THREADS
    out = tmp_path / "movie.h5"
    try:
        assert simulate.main(["--scene", "movie", "--L", "16", "--grains", "800", "--transient", "200",
                              "--out", str(out), "--quiet"]) == 0
        assert simulate.main(["--resume", "--out", str(out), "--grains", "10"]) == 2  # made in one go
        assert simulate.main(["--L", "16", "--movie", "--record", "size", "--out",
                              str(tmp_path / "x.h5")]) == 2  # frames, not tables
    finally:
        runtime.init("cpu", threads=THREADS)
    d = read_run(str(out))
    assert d.records == {} and not d.maps
    rec, count, toppling = d.frames["record"], d.frames["count"], d.frames["toppling"]
    assert count.shape == toppling.shape == (rec["duration"], 16, 16)
    assert (count[-1] > 0).sum() == rec["size"] and count[-1].sum() == rec["mass"]
    assert np.array_equal(np.cumsum(toppling, axis=0), count)  # counts so far = sum of topplers
    assert d.state["grains"][0] == 1000  # transient + the searched grains
    gif = tmp_path / "movie.gif"
    assert render.main([str(out), "--out", str(gif)]) == 0
    assert len(imageio.mimread(gif)) >= rec["duration"]
