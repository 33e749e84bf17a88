"""Named presets (`--scene NAME`), one per case of the paper, plus a default.

A scene is a set of settings in the same keys as a config file.  Layering, as
in pyro2: built-in defaults < scene < `--config FILE.toml` < command-line flags.
The built-in defaults are the `default` scene's settings (`DEFAULTS`) over the
defaults of `ModelConfig` and `RunConfig`; each value is set in one place.
Each scene records only what it needs: the statistics scenes store no maps, the
map scenes (Fig. 1) and the movie scene no record tables at all, the outflow
scenes only the outflow.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .config import ConfigError

OUTFLOW = ["outflow_bottom", "outflow_side"]


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    settings: dict[str, Any] = field(default_factory=dict)


_SCENES = [
    # open sides, random start, auto transient, 2 replicas: RunConfig's and ModelConfig's defaults
    Scene("default", "L=64, mu0=0.7, open sides, random start, auto transient: a first distribution",
          dict(L=64, mu0=0.7, grains=250_000, out="slides.h5")),
    Scene("dhar-ramaswamy", "mu0=1 check: the exact directed model (tau_t=3/2, tau_s=4/3), L=128 periodic",
          dict(L=128, mu0=1.0, boundary="periodic", init="random", transient=0, grains=500_000,
               replicas=2, out="dhar_ramaswamy.h5")),
    Scene("fig1", "Fig. 1 top: toppling maps of the largest avalanches in the scaling region, L=128, mu0=0.7",
          dict(L=128, mu0=0.7, init="random", transient="auto", grains=100_000, replicas=2,
               record="none", maps=True, out="fig1_scaling.h5")),
    Scene("fig1-erosion", "Fig. 1 bottom: a large erosional slide, L=128, mu0=0.3",
          dict(L=128, mu0=0.3, init="random", transient="auto", grains=100_000, replicas=2,
               record="none", maps=True, out="fig1_erosion.h5")),
    Scene("movie", "one large avalanche step by step (frames; render with python -m taichi_slides.render)",
          dict(L=64, mu0=0.6, init="random", transient="auto", grains=20_000, replicas=1,
               record="none", movie=True, out="movie.h5")),
    Scene("fig2", "Figs. 2-3: duration, size and mass distributions, L=128, open (set --mu0, default 0.4)",
          dict(L=128, mu0=0.4, init="random", transient="auto", grains=1_000_000, replicas=2,
               record=["duration", "size", "mass", "length", "width"], out="fig2_mu0.h5")),
    Scene("fig4", "Figs. 4, 5, 7: multifractal scaling at mu0=0.7, open (set --L: 12, 24, 48, 96, 192)",
          dict(L=48, mu0=0.7, init="random", transient="auto", grains=1_000_000, replicas=2,
               record=["duration", "size"] + OUTFLOW, out="fig4_L.h5")),
    Scene("fig6", "Fig. 6: outflow distribution, L=48, periodic (set --mu0: 1, 0.8, 0.6, 0.4, 0.2)",
          dict(L=48, mu0=0.6, boundary="periodic", init="random", transient="auto",
               grains=1_000_000, replicas=2, record=OUTFLOW, out="fig6_outflow.h5")),
    Scene("fig8", "Fig. 8: outflow time series J(t), L=54, periodic (set --mu0: 1, 0.7, 0.4, 0.3)",
          dict(L=54, mu0=0.7, boundary="periodic", init="random", transient="auto",
               grains=1_000_000, replicas=1, record=OUTFLOW, out="fig8_current.h5")),
    # the second model (docs/MODEL.md, "A second model"), its default rule redraw = toppling
    # (held thresholds): from the stable ramp at the loose angle, a fixed transient long enough
    # to fill the pile beyond it (about 0.23 L^3 grains)
    Scene("scsm", "the stochastic critical-slope model (held thresholds): sigma_1=2, sigma_2=4, p=0.5, L=64, "
                  "open, ramp start",
          dict(model="scsm", L=64, sigma_1=2, sigma_2=4, p=0.5, boundary="open", init="ramp",
               transient=100_000, grains=200_000, replicas=2, out="scsm.h5")),
    # its control (docs/MODEL.md, "the one-dimensional Oslo model"): W = 1 with periodic sides is
    # a chain of L sites; thresholds z_c in {1, 2}; the empty chain fills in about 0.9 L^2 grains
    Scene("oslo-1d", "the 1D Oslo model as scsm: W=1, periodic, sigma_1=2, sigma_2=3, p=0.5, L=128, empty start",
          dict(model="scsm", L=128, width=1, sigma_1=2, sigma_2=3, p=0.5, redraw="toppling", boundary="periodic",
               init="empty", transient=100_000, grains=500_000, replicas=2, out="oslo_1d.h5")),
]
SCENES = {s.name: s for s in _SCENES}
DEFAULTS = SCENES["default"].settings  # under every scene: L, mu0, grains and out


def get_scene(name: str) -> Scene:
    if name not in SCENES:
        raise ConfigError(f"scene must be one of {', '.join(SCENES)}, got {name!r}")
    return SCENES[name]
