"""Movies (GIF, Pillow, a fixed palette): one avalanche step by step, and the pile over many grains.

The frames are palette indices drawn with NumPy and Pillow (no antialiasing, so
that the palette stays exact and a frame can be read back: `frame_levels`).
"""
from __future__ import annotations

import matplotlib
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..lattice import down_heights
from .maps import TOPPLING_COLORS, brick_image, toppling_levels

HOT = (220, 30, 30)  # sites toppling in the frame's step
MAX_FRAMES = 1000        # default frame limit of a movie
HOLD_SECONDS = 1.5       # the closing frame of an avalanche movie
HEADER_PX, LEGEND_PX, MARGIN_PX = 30, 22, 4
TRANSPORT = "transport: i, left to right ->"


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
    sub = f", every {_ordinal(every)} step" if every > 1 else ""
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
        # on the second line, as in the avalanche frames: a long title (scsm's parameters) reaches
        # the right edge of the first
        _text(img, (width - MARGIN_PX - ImageDraw.Draw(img).textlength(TRANSPORT, font=_font()), 15),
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


def _ordinal(n: int) -> str:
    """2nd, 3rd, 4th, 11th, 21st: a frame's caption reads as English."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def local_slope(heights: np.ndarray, model) -> np.ndarray:
    """max(h - h_down) over each site's two downward neighbours (sinks read 0): what rule
    (ii) compares with sigma_c; from the lattice's neighbour tables (open or periodic)."""
    h = np.asarray(heights).astype(np.int64)
    left, right = down_heights(h, model)
    return np.maximum(h - left, h - right)
