"""Pictures: Fig. 1 toppling maps (PNG), exact count maps, avalanche and pile movies (GIF).

    python -m taichi_slides.render FILE.h5 [--out PATH] [--force]
    python -m taichi_slides.render [model and start flags, as simulate]
        (--min-size N | --min-duration T | --largest-in K) [--png PATH] [--gif PATH]
        [--exact] [--block K] [--every k] [--max-frames M] [--search-limit N]
    python -m taichi_slides.render --pile [model and start flags] --grains G --every N --gif PATH
        [--show height|slope]

Headless (matplotlib's Agg backend; GIFs through Pillow with a fixed palette).
The drawing functions take NumPy arrays; `main` runs the engines only through
`replay` (one exact replay per picked avalanche) and `FastEngine.run` (pile).

Geometry: the lattice is a brick array (odd rows sit half a cell to larger j).
In every picture the row index i (transport) runs left to right and the column
j bottom to top, and a site is twice as wide in pixels as a brick half-cell, so
odd rows sit half a site higher than even rows.
"""
from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import BoundaryNorm, ListedColormap  # noqa: E402
from PIL import Image, ImageDraw, ImageFont  # noqa: E402

# Fig. 1: untoppled white, then 1, 2, 3 and >= 4 topplings in darkening grays.
TOPPLING_COLORS = ["#ffffff", "#c8c8c8", "#909090", "#505050", "#000000"]
TOPPLING_LABELS = ["0", "1", "2", "3", "≥4"]
HOT = (220, 30, 30)  # sites toppling in the frame's step

# --exact PNG (16-bit gray, one site per block x block pixels): the value of a site
# with 0, 1, 2, 3 topplings is Fig. 1's gray (x 257), and count - 4 for count >= 4
# (black to the eye); read back exactly by `read_exact_png`.
EXACT_GRAYS = (65535, 51400, 37008, 20560)
EXACT_MAX_COUNT = EXACT_GRAYS[-1] - 1 + 4

MAX_FRAMES = 1000        # default frame limit of a movie
HOLD_SECONDS = 1.5       # the closing frame of an avalanche movie
SEARCH_LIMIT = 1_000_000
HEADER_PX, LEGEND_PX, MARGIN_PX = 30, 22, 4
TRANSPORT = "transport: i, left to right ->"


# --- maps -----------------------------------------------------------------------

def brick_image(values: np.ndarray) -> np.ndarray:
    """(L, W) site values -> (W*2+1, L) pixels: rows of the lattice become columns."""
    L, W = values.shape
    img = np.zeros((L, 2 * W + 1), dtype=values.dtype)
    for parity in (0, 1):
        rows = values[parity::2]
        img[parity::2, parity:parity + 2 * W:2] = rows
        img[parity::2, parity + 1:parity + 2 * W:2] = rows
    return img.T  # transport (row index) along x


def toppling_levels(count: np.ndarray) -> np.ndarray:
    """Map toppling counts to the five gray levels 0, 1, 2, 3, >=4."""
    return np.minimum(np.asarray(count), 4)


def toppling_map_figure(count: np.ndarray, title: str = "", ax=None):
    """A Fig. 1 style map of one avalanche's toppling counts, shape (L, W)."""
    if ax is None:
        L, W = count.shape
        fig, ax = plt.subplots(figsize=(min(12, 2 + L / 12), min(8, 1 + W / 12)), dpi=120)
    else:
        fig = ax.figure
    cmap = ListedColormap(TOPPLING_COLORS)
    norm = BoundaryNorm(np.arange(-0.5, 5.5), cmap.N)
    im = ax.imshow(brick_image(toppling_levels(count)), cmap=cmap, norm=norm, interpolation="nearest",
                   aspect="auto", origin="lower", extent=(0, count.shape[0], 0, count.shape[1]))
    ax.set_xlabel("row i (transport →)")
    ax.set_ylabel("column j")
    if title:
        ax.set_title(title, fontsize=9)
    cbar = fig.colorbar(im, ax=ax, ticks=range(5), fraction=0.03, pad=0.02)
    cbar.ax.set_yticklabels(TOPPLING_LABELS)
    cbar.set_label("topplings per site")
    return fig


def save_figure(fig, path: str) -> None:
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def exact_image(count: np.ndarray, block: int = 4) -> np.ndarray:
    """The --exact picture of a count map (L, W): uint16, (W*block + block//2, L*block).

    Site (i, j) fills the block of pixels x = i*block + a, y = (W-1-j)*block + b + o(i),
    0 <= a, b < block, with the brick offset o(i) = block//2 for even i and 0 for odd
    i (odd rows sit half a site higher).  Pixels no site covers are white (65535).
    """
    count = np.asarray(count)
    if count.size and (count.min() < 0 or count.max() > EXACT_MAX_COUNT):
        raise ValueError(f"counts must be in 0 .. {EXACT_MAX_COUNT} for an exact picture")
    L, W = count.shape
    values = np.where(count < 4, np.take(EXACT_GRAYS, np.minimum(count, 3)), count - 4).astype(np.uint16)
    img = np.full((W * block + block // 2, L * block), 65535, np.uint16)
    for parity in (0, 1):
        off = block // 2 if parity == 0 else 0
        rows = values[parity::2][:, ::-1].T  # (W, rows of this parity), j = W-1 on top
        cells = np.kron(rows, np.ones((block, block), np.uint16))
        for n, i in enumerate(range(parity, L, 2)):
            img[off:off + W * block, i * block:(i + 1) * block] = cells[:, n * block:(n + 1) * block]
    return img


def decode_exact(img: np.ndarray, block: int) -> np.ndarray:
    """The count map of an `exact_image`; refuses a picture whose blocks are not uniform."""
    img = np.asarray(img)
    L, W = img.shape[1] // block, (img.shape[0] - block // 2) // block
    if img.ndim != 2 or img.shape != (W * block + block // 2, L * block):
        raise ValueError(f"not an exact picture with {block} x {block} blocks: shape {img.shape}")
    count = np.zeros((L, W), np.int64)
    for i in range(L):
        off = block // 2 if i % 2 == 0 else 0
        col = img[off:off + W * block, i * block:(i + 1) * block].reshape(W, block, block)
        if not np.all(col == col[:, :1, :1]):
            raise ValueError(f"row {i}: a block is not uniform (smoothed or not an exact picture)")
        v = col[::-1, 0, 0].astype(np.int64)  # j = 0 at the bottom
        count[i] = np.select([v == g for g in EXACT_GRAYS], range(4), default=v + 4)
    return count


def write_exact_png(count: np.ndarray, path: str, block: int = 4) -> None:
    Image.fromarray(exact_image(count, block)).save(path, format="PNG")  # 16-bit gray, lossless


def read_exact_png(path: str, block: int = 4) -> np.ndarray:
    with Image.open(path) as im:
        return decode_exact(np.asarray(im).astype(np.int64), block)


# --- movies: palette frames -----------------------------------------------------

def _rgb(hex_color: str) -> tuple[int, int, int]:
    return tuple(int(hex_color[k:k + 2], 16) for k in (1, 3, 5))


# palette indices of an avalanche movie: the five gray levels, then the highlight
PAL_HOT, PAL_EDGE = 5, 6
AVALANCHE_PALETTE = [*(_rgb(c) for c in TOPPLING_COLORS), HOT, (150, 170, 210)]
_FONT = None


def _font():
    global _FONT
    if _FONT is None:
        _FONT = ImageFont.load_default()
    return _FONT


def _text(img: Image.Image, xy, text: str, fill: int) -> None:
    draw = ImageDraw.Draw(img)
    draw.fontmode = "1"  # no antialiasing: the palette stays exact
    draw.text(xy, text, fill=fill, font=_font())


def movie_scale(L: int, W: int) -> int:
    """Pixels per half-site, so that the lattice is about 512 pixels on its longer side."""
    return max(1, 256 // max(L, W, 1))


def lattice_pixels(levels: np.ndarray, scale: int) -> np.ndarray:
    """(L, W) palette indices -> the lattice part of a frame, (2W+1)*scale x 2L*scale."""
    img = brick_image(levels)[::-1]  # j = 0 at the bottom
    return np.kron(img, np.ones((scale, 2 * scale), img.dtype))


def _frame_size(L: int, W: int, scale: int) -> tuple[int, int]:
    return HEADER_PX + (2 * W + 1) * scale + LEGEND_PX, max(2 * L * scale, 360) + 2 * MARGIN_PX


def avalanche_frame(count: np.ndarray, active: np.ndarray | None, lines: tuple[str, str],
                    scale: int) -> np.ndarray:
    """One movie frame as palette indices: two lines of text, the gray levels of the
    toppling counts so far, the sites toppling now in red, and Fig. 1's legend."""
    L, W = count.shape
    levels = toppling_levels(count).astype(np.uint8)
    if active is not None:
        levels = np.where(np.asarray(active) > 0, PAL_HOT, levels).astype(np.uint8)
    h, w = _frame_size(L, W, scale)
    frame = np.zeros((h, w), np.uint8)
    lat = lattice_pixels(levels, scale)
    frame[HEADER_PX:HEADER_PX + lat.shape[0], MARGIN_PX:MARGIN_PX + lat.shape[1]] = lat
    _outline(frame, HEADER_PX, MARGIN_PX, lat.shape, PAL_EDGE)
    img = Image.fromarray(frame, mode="P")
    _text(img, (MARGIN_PX, 2), lines[0], 4)
    _text(img, (MARGIN_PX, 15), lines[1], 4)
    # grains move to larger i, left to right (rule (ii) topples downward)
    _text(img, (w - MARGIN_PX - ImageDraw.Draw(img).textlength(TRANSPORT, font=_font()), 15), TRANSPORT, 4)
    y = h - LEGEND_PX + 5
    x = MARGIN_PX
    _text(img, (x, y), "topplings:", 4)
    x += 62
    draw = ImageDraw.Draw(img)
    for k, label in enumerate(["0", "1", "2", "3", ">=4"]):
        draw.rectangle([x, y, x + 11, y + 11], fill=k, outline=4)
        _text(img, (x + 15, y), label, 4)
        x += 22 + 7 * len(label)
    draw.rectangle([x + 6, y, x + 17, y + 11], fill=PAL_HOT, outline=4)
    _text(img, (x + 21, y), "toppling now", 4)
    return np.asarray(img)


def _outline(frame: np.ndarray, y0: int, x0: int, shape, color: int) -> None:
    """A one-pixel line just outside the lattice, so that its edges show on white."""
    h, w = shape
    frame[y0 - 1, x0 - 1:x0 + w + 1] = frame[y0 + h, x0 - 1:x0 + w + 1] = color
    frame[y0 - 1:y0 + h + 1, x0 - 1] = frame[y0 - 1:y0 + h + 1, x0 + w] = color


def frame_levels(rgb: np.ndarray, L: int, W: int, scale: int) -> np.ndarray:
    """Read a decoded avalanche frame (RGB) back: gray level per site, PAL_HOT where red."""
    colors = np.array(AVALANCHE_PALETTE)
    out = np.zeros((L, W), np.int64)
    for i in range(L):
        for j in range(W):
            r = 2 * W - 2 * j - (i % 2)  # the site's upper brick pixel, after the flip
            y = HEADER_PX + r * scale + scale // 2
            x = MARGIN_PX + i * 2 * scale + scale
            px = np.asarray(rgb[y, x, :3], int)
            out[i, j] = int(np.argmin(np.abs(colors - px).sum(axis=1)))
    return out


def shown_steps(duration: int, every: int, max_frames: int) -> tuple[list[int], bool]:
    """Steps (1-based) a movie shows: every `every`-th and the last; cut to `max_frames`."""
    steps = list(range(every, duration + 1, every))
    if not steps or steps[-1] != duration:
        steps.append(duration)
    return steps[:max_frames], len(steps) > max_frames


def avalanche_movie(frames, title: str, every: int = 1, max_frames: int = MAX_FRAMES,
                    progress=None) -> tuple[list[np.ndarray], bool]:
    """Palette frames of one replayed avalanche: one per shown step, then the final map.

    frames[t-1] = (counts after step t, sites toppling in step t).  Returns the images
    and whether the movie was cut short by `max_frames` (the closing frame says so).
    """
    duration = len(frames)
    count_end = frames[-1][0]
    L, W = count_end.shape
    scale = movie_scale(L, W)
    steps, cut = shown_steps(duration, every, max_frames)
    sub = f", every {every}th step" if every > 1 else ""
    images = []
    for t in steps:
        count, active = frames[t - 1]
        images.append(avalanche_frame(count, active, (title, f"step {t} of duration {duration}{sub}"),
                                      scale))
        if progress is not None:
            progress(1)
    end = (f"final map; movie cut short at step {steps[-1]} of {duration} (frame limit)" if cut
           else f"final map: duration {duration}")
    images.append(avalanche_frame(count_end, None, (title, end), scale))
    return images, cut


def write_gif(images: list[np.ndarray], palette, path: str, durations_ms: list[int]) -> None:
    """A looping GIF of palette frames (Pillow stores only what changes between frames)."""
    flat = [c for rgb in palette for c in rgb]
    pil = []
    for a in images:
        im = Image.fromarray(np.ascontiguousarray(a, np.uint8), mode="P")
        im.putpalette(flat)
        pil.append(im)
    pil[0].save(path, format="GIF", save_all=True, append_images=pil[1:], duration=durations_ms,
                loop=0, optimize=False, disposal=1)


def frame_ms(fps: float) -> int:
    """GIF frame durations are whole centiseconds (browsers slow down those under 20 ms)."""
    return max(20, int(round(100 / fps)) * 10)


def avalanche_gif(images: list[np.ndarray], path: str, fps: float) -> None:
    ms = frame_ms(fps)
    write_gif(images, AVALANCHE_PALETTE, path, [ms] * (len(images) - 1) + [int(HOLD_SECONDS * 1000)])


# --- pile movies ------------------------------------------------------------------

PILE_UI = [(255, 255, 255), (0, 0, 0), (150, 150, 150), (220, 30, 30)]  # bg, text, J, cursor
PILE_LEVELS = 240
PILE_STRIP_PX = 70
PILE_LEGEND_PX = 18   # the row of colour boxes under the lattice


def pile_palette():
    # light for 0 (most sites), dark for the steep or tall ones: 0 and 1 stay apart
    cmap = matplotlib.colormaps["YlGnBu"]
    ramp = [tuple(int(round(255 * c)) for c in cmap(k / (PILE_LEVELS - 1))[:3]) for k in range(PILE_LEVELS)]
    return PILE_UI + [(0, 0, 0)] * (16 - len(PILE_UI)) + ramp


def pile_scale(fields: np.ndarray) -> int:
    """Top of the pile movie's colour scale: the 99.9th percentile of the whole movie's
    (integer) values, at least 2.  Stated on every frame; higher values take the top
    colour.  The mean slope at mu0 = 0.2 is ~0.3 (most sites 0 or 1), so a scale to
    sigma_c = 8 would draw a nearly uniform lattice."""
    return int(max(np.ceil(np.percentile(fields, 99.9)), 2))


def strip_max(J: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(largest J of the grains under each of `width` strip pixels, pixel edges in grains):
    the largest, so that a single discharge stands out of the hundreds of grains a pixel holds."""
    edges = np.linspace(0, J.size, width + 1).astype(np.int64)
    top = np.array([J[a:b].max() if b > a else 0 for a, b in zip(edges[:-1], edges[1:])], np.int64)
    return top, edges


def _colour_legend(img: Image.Image, x: int, y: int, vmax: int, label: str) -> None:
    """One box per value 0 .. vmax (the last one: vmax and above), after `label`."""
    draw = ImageDraw.Draw(img)
    _text(img, (x, y), label, 1)
    x += int(draw.textlength(label, font=_font())) + 6
    values = list(range(vmax + 1)) if vmax <= 16 else [round(k * vmax / 8) for k in range(9)]
    for v in values:
        lev = 16 + int(round(v / vmax * (PILE_LEVELS - 1)))
        draw.rectangle([x, y, x + 11, y + 11], fill=lev, outline=1)
        text = f">={v}" if v == vmax else f"{v}"
        _text(img, (x + 14, y), text, 1)
        x += 18 + int(draw.textlength(text, font=_font()))


def pile_movie(fields: np.ndarray, grains: np.ndarray, J: np.ndarray, label: str, vmax: int,
               title: str, progress=None) -> list[np.ndarray]:
    """Palette frames of a pile movie: `fields` (frames, L, W) after `grains[k]` grains,
    coloured on 0 .. vmax (clipped above) with a legend of the colours, and the outflow
    J (all grains) as a strip below, up to now: the largest J under each pixel."""
    n, L, W = fields.shape
    scale = movie_scale(L, W)
    lat_h, lat_w = (2 * W + 1) * scale, 2 * L * scale
    width = max(lat_w, 360) + 2 * MARGIN_PX
    strip_w = width - 2 * MARGIN_PX
    height = HEADER_PX + lat_h + PILE_LEGEND_PX + 16 + PILE_STRIP_PX + 14
    top_j, edges = strip_max(J, strip_w)
    jtop = max(int(top_j.max(initial=0)), 1)
    bar = np.round(top_j / jtop * (PILE_STRIP_PX - 1)).astype(int)
    per_px = J.size / strip_w
    frames = []
    for k in range(n):
        frame = np.zeros((height, width), np.uint8)
        lev = np.clip(np.round(fields[k] / vmax * (PILE_LEVELS - 1)), 0, PILE_LEVELS - 1)
        lat = lattice_pixels((16 + lev).astype(np.uint8), scale)
        frame[HEADER_PX:HEADER_PX + lat_h, MARGIN_PX:MARGIN_PX + lat_w] = lat
        _outline(frame, HEADER_PX, MARGIN_PX, lat.shape, 2)
        top = HEADER_PX + lat_h + PILE_LEGEND_PX + 16
        base = top + PILE_STRIP_PX - 1
        now = int(np.searchsorted(edges, grains[k], side="right")) - 1
        for x in range(min(now + 1, strip_w)):
            if bar[x] > 0:
                frame[base - bar[x] + 1:base + 1, MARGIN_PX + x] = 2
        frame[top:base + 1, MARGIN_PX + min(now, strip_w - 1)] = 3
        frame[base + 1, MARGIN_PX:MARGIN_PX + strip_w] = 1
        img = Image.fromarray(frame, mode="P")
        _text(img, (MARGIN_PX, 2), title, 1)
        _text(img, (MARGIN_PX, 15), f"grain {int(grains[k]):,}: {label}; mean {fields[k].mean():.3f}, "
                                    f"largest {fields[k].max():g}", 1)
        _text(img, (width - MARGIN_PX - ImageDraw.Draw(img).textlength(TRANSPORT, font=_font()), 2),
              TRANSPORT, 1)
        _colour_legend(img, MARGIN_PX, HEADER_PX + lat_h + 4, vmax, f"{label.split(' max')[0]}:")
        _text(img, (MARGIN_PX, top - 14), f"outflow J: largest single J of the {per_px:.0f} grains under "
                                          f"each pixel (top {jtop})", 1)
        _text(img, (MARGIN_PX, base + 2), "0", 1)
        right = f"{J.size:,} grains"
        _text(img, (width - MARGIN_PX - ImageDraw.Draw(img).textlength(right, font=_font()), base + 2),
              right, 1)
        frames.append(np.asarray(img))
        if progress is not None:
            progress(1)
    return frames


# --- the command line -------------------------------------------------------------

class RenderError(Exception):
    """Bad input or nothing to render: one line, exit status 2, nothing written."""


def _check_out(path: str, ext: str, force: bool, flag: str) -> str:
    if not path.lower().endswith(ext):
        raise RenderError(f"{flag}: {path} must end in {ext}")
    if os.path.isdir(path):
        raise RenderError(f"{flag}: {path} is a directory; name a file")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise RenderError(f"{flag}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise RenderError(f"{flag}: directory {parent} is not writable")
    if os.path.lexists(path):
        if not os.path.isfile(path) or os.path.islink(path):
            raise RenderError(f"{flag}: {path} exists and is not a regular file; it is never replaced")
        if not force:
            raise RenderError(f"{flag}: {path} exists; use --force to overwrite it")
    return path


def _write_atomic(path: str, writer) -> None:
    """Write through a sibling and rename it into place: a failed write leaves `path` as it was."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.partial-{os.getpid()}{ext}"
    try:
        writer(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise RenderError(message)


def _bar(quiet: bool, total, desc: str, unit: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=unit, unit_scale=True, disable=quiet, file=sys.stderr,
                dynamic_ncols=True)


def _render_file(argv: list[str]) -> int:
    """render FILE.h5: a GIF of a movie run's frames, or a PNG of a maps run's largest avalanche."""
    from .recorder import RunFileError, read_run
    p = _Parser(prog="python -m taichi_slides.render FILE.h5")
    p.add_argument("file")
    p.add_argument("--out", help="output image (default: FILE with .gif or .png)")
    p.add_argument("--fps", type=float, default=15.0)
    p.add_argument("--every", type=int, default=1, help="every k-th step of a movie")
    p.add_argument("--max-frames", type=int, default=MAX_FRAMES)
    p.add_argument("--exact", action="store_true", help="an exact PNG of the map (see --block)")
    p.add_argument("--block", type=int, default=4, help="pixels per site of --exact")
    p.add_argument("--force", action="store_true", help="overwrite an existing image")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    _check_numbers(a)
    try:
        d = read_run(a.file, records=False)
    except (RunFileError, OSError) as exc:
        raise RenderError(str(exc)) from None
    stem = a.file[:-3] if a.file.endswith(".h5") else a.file
    if d.frames:
        out = _check_out(a.out or stem + ".gif", ".gif", a.force, "--out")
        rec = d.frames["record"]
        frames = list(zip(d.frames["count"], d.frames["toppling"]))
        title = (f"L={d.model.L} {d.model.label}: grain {d.frames['grain']}, replica "
                 f"{d.frames['replica']}, size {rec['size']}, mass {rec['mass']}")
        with _bar(a.quiet, min(len(frames), a.max_frames), "frames", " frames") as bar:
            images, cut = avalanche_movie(frames, title, a.every, a.max_frames, bar.update)
        _write_atomic(out, lambda path: avalanche_gif(images, path, a.fps))
        print(f"{out}: {len(images)} frames of grain {d.frames['grain']} (replica {d.frames['replica']}), "
              f"duration {rec['duration']}, size {rec['size']}, mass {rec['mass']}"
              + ("; cut short by --max-frames" if cut else ""))
    elif d.maps:
        out = _check_out(a.out or stem + ".png", ".png", a.force, "--out")
        r = int(np.argmax(d.maps["size"]))
        count = d.maps["count"][r]
        if a.exact:
            _write_atomic(out, lambda path: write_exact_png(count, path, a.block))
        else:
            title = (f"L={d.model.L}, {d.model.label}: size {int(d.maps['size'][r])}, "
                     f"mass {int(count.sum())}, grain {int(d.maps['grain'][r])}")
            _write_atomic(out, lambda path: save_figure(toppling_map_figure(count, title=title), path))
        print(f"{out}: the largest avalanche of replica {r}")
    else:
        raise RenderError(f"{a.file} holds neither frames (--scene movie) nor maps (--maps)")
    return 0


def _check_numbers(a) -> None:
    if not (0 < a.fps <= 100):
        raise RenderError(f"--fps must be in (0, 100], got {a.fps}")
    if a.every < 1:
        raise RenderError(f"--every must be >= 1, got {a.every}")
    if not (1 <= a.max_frames <= 100_000):
        raise RenderError(f"--max-frames must be in 1 .. 100000, got {a.max_frames}")
    if not (1 <= getattr(a, "block", 1) <= 64):
        raise RenderError(f"--block must be in 1 .. 64, got {a.block}")


RENDER_KEYS = ("min_size", "min_duration", "largest_in", "search_limit", "png", "gif", "exact",
               "block", "every", "max_frames", "fps", "force", "quiet", "pile", "grains", "show")


def build_parser() -> argparse.ArgumentParser:
    from .simulate import add_model_flags, add_start_flags
    p = _Parser(prog="python -m taichi_slides.render", argument_default=argparse.SUPPRESS,
                description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_flags(p)
    add_start_flags(p)
    g = p.add_argument_group("which avalanche (one of)")
    g.add_argument("--min-size", type=int, default=None, help="the first avalanche of size >= N")
    g.add_argument("--min-duration", type=int, default=None, help="the first of duration >= T")
    g.add_argument("--largest-in", type=int, default=None, help="the largest of the next K grains")
    g.add_argument("--search-limit", type=int, default=SEARCH_LIMIT,
                   help=f"grains searched at most for --min-size/--min-duration (default {SEARCH_LIMIT:,})")
    o = p.add_argument_group("output")
    o.add_argument("--png", default=None, help="the map (Fig. 1 style; --exact: exact counts)")
    o.add_argument("--gif", default=None, help="the movie")
    o.add_argument("--exact", action="store_true", default=False,
                   help="--png as a lossless 16-bit picture, one site per --block pixels squared")
    o.add_argument("--block", type=int, default=4, help="pixels per site side of --exact (default 4)")
    o.add_argument("--every", type=int, default=1, help="every k-th step (pile: every N grains)")
    o.add_argument("--max-frames", type=int, default=MAX_FRAMES, help=f"frame limit (default {MAX_FRAMES})")
    o.add_argument("--fps", type=float, default=15.0, help="frames per second (default 15)")
    o.add_argument("--force", action="store_true", default=False, help="overwrite existing images")
    o.add_argument("--quiet", action="store_true", default=False, help="no progress bars")
    m = p.add_argument_group("pile movie")
    m.add_argument("--pile", action="store_true", default=False, help="a movie of the pile")
    m.add_argument("--grains", type=int, default=None, help="grains to drive (after the transient)")
    m.add_argument("--show", choices=["height", "slope"], default="height",
                   help="heights, or the local slope max(h - h_down) over the two downward neighbours")
    return p


def _plan(argv: list[str]):
    from .simulate import UsageError, resolve_start
    from .config import ConfigError
    args = vars(build_parser().parse_args(argv))
    a = argparse.Namespace(**{k: args.pop(k) for k in RENDER_KEYS})
    _check_numbers(a)
    chosen = [k for k in ("min_size", "min_duration", "largest_in") if getattr(a, k) is not None]
    if a.pile:
        if chosen:
            raise RenderError(f"--pile draws the pile, not one avalanche; drop --{chosen[0].replace('_', '-')}")
        if a.png or a.exact:
            raise RenderError("--pile makes a --gif only")
        if a.gif is None or a.grains is None:
            raise RenderError("--pile needs --grains G and --gif PATH")
        if a.grains < 1:
            raise RenderError(f"--grains must be >= 1, got {a.grains}")
        if a.grains // a.every > a.max_frames:
            raise RenderError(f"--grains {a.grains} --every {a.every} makes {a.grains // a.every} frames, "
                              f"more than --max-frames {a.max_frames}; raise --every")
        if a.grains // a.every < 1:
            raise RenderError(f"--every {a.every} is more than --grains {a.grains}: no frame")
        if a.grains % a.every:
            raise RenderError(f"--grains {a.grains} must be a multiple of --every {a.every} "
                              f"(one frame every {a.every} grains)")
    else:
        if len(chosen) != 1:
            raise RenderError("give one of --min-size N, --min-duration T, --largest-in K "
                              "(or a run file, or --pile)")
        if a.grains is not None:
            raise RenderError("--grains is for --pile; the search limit is --search-limit")
        if a.png is None and a.gif is None:
            raise RenderError("give --png PATH and/or --gif PATH")
        if a.exact and a.png is None:
            raise RenderError("--exact makes the --png picture; give --png PATH")
        if a.search_limit < 1:
            raise RenderError(f"--search-limit must be >= 1, got {a.search_limit}")
        a.kind = chosen[0]
        _criterion(a)
    if a.png and a.gif and os.path.abspath(a.png) == os.path.abspath(a.gif):
        raise RenderError("--png and --gif name the same file")
    if a.png:
        _check_out(a.png, ".png", a.force, "--png")
    if a.gif:
        _check_out(a.gif, ".gif", a.force, "--gif")
    try:  # the pile movie starts where it is put: no transient unless asked
        scene, model, run = resolve_start(args, 1, {"transient": 0} if a.pile else None)
    except (UsageError, ConfigError) as exc:
        raise RenderError(str(exc)) from None
    a.kind = chosen[0] if chosen else None
    return a, scene, model, run


def _criterion(a):
    from .config import ConfigError
    from .replay import Criterion
    try:
        return Criterion(a.kind, getattr(a, a.kind))
    except ConfigError as exc:
        raise RenderError(str(exc)) from None


def _start(model, run, quiet: bool):
    """A one-replica fast engine in the run's initial state, after its transient."""
    from . import runtime
    from .engine import FastEngine
    from .runner import Plan, drive_transient, start_engine
    runtime.init(run.arch, run.threads)
    fast = FastEngine(model, replicas=1, seed=run.seed, batch=min(run.batch, 4096))
    start_engine(fast, run)
    if not drive_transient(Plan(model=model, run=run, out="-", quiet=quiet), fast):
        fast.close()
        raise KeyboardInterrupt
    return fast


def _render_criterion(a, model, run) -> int:
    from .replay import find_and_replay
    crit = _criterion(a)
    fast = _start(model, run, a.quiet)
    try:
        total = crit.value if a.kind == "largest_in" else a.search_limit
        with _bar(a.quiet, total, "searching", " grains") as bar:
            rep = find_and_replay(fast, crit, a.search_limit, progress=bar.update)
    finally:
        fast.close()
    rec, count = rep.record, rep.frames[-1][0]
    print(f"render: grain index {rep.grain} (seed {run.seed}), {crit}: size {rec['size']}, "
          f"duration {rec['duration']}, mass {rec['mass']}, outflow "
          f"{rec['outflow_bottom'] + rec['outflow_side']}; {rep.searched:,} grains searched after "
          f"the transient")
    title = (f"L={model.L} {model.label} seed {run.seed}: grain {rep.grain}, size {rec['size']}, "
             f"mass {rec['mass']}")
    if a.png:
        if a.exact:
            _write_atomic(a.png, lambda path: write_exact_png(count, path, a.block))
        else:
            _write_atomic(a.png, lambda path: save_figure(toppling_map_figure(count, title=title), path))
        print(f"{a.png}: the map" + (f" (exact, {a.block} x {a.block} pixels per site)" if a.exact else ""))
    if a.gif:
        with _bar(a.quiet, None, "frames", " frames") as bar:
            images, cut = avalanche_movie(rep.frames, title, a.every, a.max_frames, bar.update)
        _write_atomic(a.gif, lambda path: avalanche_gif(images, path, a.fps))
        print(f"{a.gif}: {len(images)} frames ({len(images) - 1} steps and the final map)"
              + (f"; cut short at --max-frames {a.max_frames} of {rec['duration']} steps: raise --every"
                 if cut else ""))
        if cut:
            print(f"render: warning: the movie was cut short after {a.max_frames} frames", file=sys.stderr)
    return 0


def local_slope(heights: np.ndarray, model) -> np.ndarray:
    """max(h - h_down) over each site's two downward neighbours (sinks read 0): what rule
    (ii) compares with sigma_c; from the lattice's neighbour tables (open or periodic)."""
    from .lattice import down_heights
    h = np.asarray(heights).astype(np.int64)
    left, right = down_heights(h, model)
    return np.maximum(h - left, h - right)


def _render_pile(a, model, run) -> int:
    fast = _start(model, run, a.quiet)
    n = a.grains // a.every
    fields = np.zeros((n, model.L, model.W), np.float64)
    grains = np.zeros(n, np.int64)
    J = []
    try:
        with _bar(a.quiet, n * a.every, "driving", " grains") as bar:
            for k in range(n):
                rec = fast.run(a.every, progress=bar.update)
                J.append(rec["outflow_bottom"][0] + rec["outflow_side"][0])
                h = fast.heights()[0]
                fields[k] = h if a.show == "height" else local_slope(h, model)
                grains[k] = (k + 1) * a.every
    finally:
        fast.close()
    J = np.concatenate(J)
    vmax = pile_scale(fields)
    label = "heights" if a.show == "height" else "local slope max(h - h_down)"
    slope = f" sigma_c={model.sigma_c}" if model.model == "tadic" else ""  # scsm's label names its slopes
    title = f"pile: L={model.L} W={model.W} {model.label} {model.boundary}{slope} seed {run.seed}"
    with _bar(a.quiet, n, "frames", " frames") as bar:
        images = pile_movie(fields, grains, J, label, vmax, title, bar.update)
    ms = frame_ms(a.fps)
    _write_atomic(a.gif, lambda path: write_gif(images, pile_palette(), path,
                                                [ms] * (n - 1) + [int(HOLD_SECONDS * 1000)]))
    print(f"{a.gif}: {n} frames, one every {a.every} grains; colours 0 .. {vmax} (clipped above); "
          f"mean J {J.mean():.4f}, largest J {J.max()}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and not argv[0].startswith("-"):
            return _render_file(argv)
        a, _scene, model, run = _plan(argv)
        return _render_pile(a, model, run) if a.pile else _render_criterion(a, model, run)
    except RenderError as exc:
        print(f"render: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # NothingToReplay, RuntimeSetupError: one line, nothing written
        from .replay import NothingToReplay
        from .runtime import RuntimeSetupError
        if isinstance(exc, (NothingToReplay, RuntimeSetupError)):
            print(f"render: {'nothing found' if isinstance(exc, NothingToReplay) else 'error'}: {exc}; "
                  "no file written", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print("render: interrupted; no file written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
