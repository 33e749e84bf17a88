"""The analysis functions scripts/reproduce.py added: per-grain means, the time-averaged
height from conservation, the exponential fit of the Fig. 6 inset."""
import numpy as np

from taichi_slides import ModelConfig
from taichi_slides import analysis as A
from taichi_slides.engine import FastEngine


def test_time_mean_height_is_the_exact_content_series_of_the_engine():
    # conservation: content after grain g = final content - (grains after g) + their outflow
    cfg = ModelConfig(L=12, W=9, mu0=0.6, boundary="open")
    eng = FastEngine(cfg, replicas=2, seed=4, check_conservation=True)
    eng.initialize("random")
    recs = eng.run(3000)
    content = eng.take_content()                       # (replicas, grains): grains on the lattice
    J = [recs["outflow_bottom"][r] + recs["outflow_side"][r] for r in range(2)]
    h = A.time_mean_height(J, eng.heights())
    assert abs(h.value - content.mean() / cfg.sites) < 1e-12
    first = A.time_mean_height(J, eng.heights(), first=1000)
    assert abs(first.value - content[:, :1000].mean() / cfg.sites) < 1e-12
    eng.close()


def test_mean_per_grain_and_its_block_error():
    const = A.mean_per_grain([np.full(4000, 3.0), np.full(4000, 3.0)])
    assert const.value == 3.0 and const.stat == 0.0
    rng = np.random.default_rng(1)
    x = [rng.normal(5.0, 2.0, 50_000) for _ in range(2)]
    m = A.mean_per_grain(x)
    expected = 2.0 / np.sqrt(100_000)
    assert abs(m.value - 5.0) < 4 * expected            # 4 sigma
    assert 0.7 < m.stat / expected < 1.3                # 40 blocks: the error of the error is ~ 11 %


def test_exponential_fit_recovers_the_rate_and_sees_curvature():
    mu = np.linspace(0.2, 1.0, 9)
    y = 7.0 * np.exp(-2.5 * mu)
    f = A.fit_exponential(mu, y, 0.01 * y)
    assert abs(f.rate.value - 2.5) < 1e-9 and abs(f.amplitude - 7.0) < 1e-9
    assert abs(f.curvature.value) < 1e-6 and f.chi2 < 1e-12
    g = A.fit_exponential(mu, np.exp(-2.5 * mu + 3.0 * mu ** 2), 0.01 * y)   # faster than exponential
    assert abs(g.curvature.value - 3.0) < 1e-6 and abs(g.curvature.value) > 3 * g.curvature.stat
