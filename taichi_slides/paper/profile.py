"""The emergent density profile <h>(i): the mean height of each row in the steady state.

Records hold no per-row heights, so this samples them: a `FastEngine` drives a
transient, then `samples` times drives `every` grains per replica and takes the mean
height of every row of every replica (the engine's `heights()`, one copy of the
lattice per sample).  What it costs: the grains themselves, plus one (R, L, W) copy
per sample (at L = 512 and 4 replicas, 8 MiB and a few ms each); nothing is stored
per grain.  Errors are batch means: each replica's series of samples is cut into
`batches` consecutive batches, and the spread of the batch means over all replicas'
batches gives the error of the mean.  A batch must be long against the correlation
time of the row means, which is about L^2 grains in the middle rows (measured: the
integrated autocorrelation time is 0.5 L^2 at L = 16 and 1.4 L^2 at L = 32, mu0 = 1;
0.9 L^2 at L = 32, mu0 = 0.4): batches of 5 L^2 still gave errors too small by about
1.5 (chi^2 46 for 16 rows at L = 16), batches of 20 L^2 did not (chi^2 24).

Compute only: the caller caches the arrays (`taichi_slides.paper.campaign`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

BATCHES = 10
MIN_BATCH_L2 = 8     # grains per batch, in units of L^2 (see above)


@dataclass
class Profile:
    """Per-row mean heights: rows (L,), h and h_err (L,), with what they cost."""
    L: int
    mu0: float
    rows: np.ndarray
    h: np.ndarray
    h_err: np.ndarray
    samples: int
    every: int
    replicas: int
    transient: int
    wall_seconds: float

    def to_dict(self) -> dict:
        return {"L": self.L, "mu0": self.mu0, "rows": self.rows.tolist(), "h": self.h.tolist(),
                "h_err": self.h_err.tolist(), "samples": self.samples, "every": self.every,
                "replicas": self.replicas, "transient": self.transient,
                "wall_seconds": round(self.wall_seconds, 2)}


def batch_means(series: np.ndarray, batches: int = BATCHES) -> tuple[np.ndarray, np.ndarray]:
    """series (R, S, L) of row means -> (mean, error) over rows, from R x batches batch means."""
    R, S, L = series.shape
    if S < batches:
        raise ValueError(f"samples must be >= {batches} (the batches of the error), got {S}")
    usable = (S // batches) * batches
    means = series[:, :usable].reshape(R, batches, usable // batches, L).mean(axis=2).reshape(-1, L)
    return means.mean(axis=0), means.std(axis=0, ddof=1) / np.sqrt(means.shape[0])


def sample_profile(L: int, mu0: float, *, replicas: int = 2, seed: int = 1, transient: int,
                   samples: int, every: int, batches: int = BATCHES, progress=None,
                   **model) -> Profile:
    """Drive `transient` grains per replica from the random start, then sample the rows.

    Each replica's `samples` are cut into `batches` batches, each of at least
    MIN_BATCH_L2 L^2 grains (refused otherwise: the errors would be too small).
    Needs `taichi_slides.runtime.init` first.  `model`: further ModelConfig keys (hc,
    sigma_c, boundary, ...).
    """
    if (samples // batches) * every < MIN_BATCH_L2 * L * L:
        raise ValueError(f"a batch of samples must span >= {MIN_BATCH_L2} L^2 grains, got "
                         f"{samples // batches} x {every} at L = {L}")
    from taichi_slides import ModelConfig
    from taichi_slides.engine import FastEngine
    cfg = ModelConfig(L=L, mu0=mu0, **model)
    start = time.perf_counter()
    series = np.empty((replicas, samples, L))
    with FastEngine(cfg, replicas=replicas, seed=seed, batch=min(every, 65536)) as eng:
        eng.initialize("random")
        if transient:
            eng.run(transient)
        for s in range(samples):
            eng.run(every)
            series[:, s] = eng.heights().mean(axis=2)
            if progress is not None:
                progress(s + 1, samples)
    h, err = batch_means(series, batches)
    return Profile(L, mu0, np.arange(L), h, err, samples, every, replicas, transient,
                   time.perf_counter() - start)
