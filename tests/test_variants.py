"""The variant stepper of the disagreement study (taichi_slides.paper.variants).

With every switch at "model" it must be the project's engine bit for bit, so
that what a switch changes is the switch alone; each switch is checked against
a case where its effect is known exactly.
"""
import numpy as np
import pytest

from taichi_slides import ModelConfig
from taichi_slides.engine import FastEngine
from taichi_slides.paper.variants import VariantEngine


def _run(engine_cls, cfg, grains=3000, seed=3, **kw):
    eng = engine_cls(cfg, replicas=2, seed=seed, **kw)
    eng.initialize("random")
    recs = eng.run(grains)
    heights = eng.heights()
    if hasattr(eng, "close"):
        eng.close()
    return recs, heights


@pytest.mark.parametrize("cfg", [
    ModelConfig(L=16, mu0=0.4),
    ModelConfig(L=12, W=9, mu0=0.7, sigma_c=2, boundary="periodic"),   # rule (ii) and ties busy
    ModelConfig(L=16, mu0=0.3, sigma_c=3, hc=3),
    ModelConfig(L=16, mu0=0.6, disorder="global"),
])
def test_all_switches_off_is_the_engine_bit_for_bit(cfg):
    fast, h_fast = _run(FastEngine, cfg)
    var, h_var = _run(VariantEngine, cfg)
    for name, values in var.items():
        assert np.array_equal(fast[name], values), name
    assert np.array_equal(h_fast, h_var)


def test_waiting_stop_rule_gives_the_deterministic_model_at_any_mu0():
    # The directed model with hc = 2 is abelian and rule (ii) cannot fire while all
    # heights stay below 4 < sigma_c: if a rejected draw only delays a toppling,
    # every avalanche topples exactly the sites of the mu0 = 1 avalanche, once each.
    dr, h_dr = _run(FastEngine, ModelConfig(L=16, mu0=1.0), grains=4000, seed=5)
    for mu0 in (0.5, 0.2):
        var, h_var = _run(VariantEngine, ModelConfig(L=16, mu0=mu0), grains=4000, seed=5, stop="stable")
        assert np.array_equal(var["size"], dr["size"]) and np.array_equal(var["mass"], dr["mass"])
        assert np.array_equal(h_var, h_dr)
        assert np.all(var["duration"] >= dr["duration"]) and np.any(var["duration"] > dr["duration"])


def test_own_height_reading_changes_nothing_at_mu0_1_and_something_below():
    # At mu0 = 1 a site can only become unstable by receiving grains (its own change).
    cfg = ModelConfig(L=16, mu0=1.0)
    assert all(np.array_equal(a, b) for a, b in zip(_run(FastEngine, cfg)[0].values(),
                                                     _run(VariantEngine, cfg, affected="own")[0].values()))
    cfg = ModelConfig(L=16, mu0=0.4)
    fast, var = _run(FastEngine, cfg)[0], _run(VariantEngine, cfg, affected="own")[0]
    assert not np.array_equal(fast["size"], var["size"])


def test_slope_first_differs_only_when_rule_ii_fires():
    never = ModelConfig(L=16, mu0=0.5, sigma_c=64)  # no slope reaches 64 here
    assert all(np.array_equal(a, b) for a, b in zip(_run(FastEngine, never)[0].values(),
                                                     _run(VariantEngine, never, rule_order="slope_first")[0].values()))
    steep = ModelConfig(L=16, mu0=0.5, sigma_c=2)
    fast, var = _run(FastEngine, steep)[0], _run(VariantEngine, steep, rule_order="slope_first")[0]
    assert not np.array_equal(fast["grains_moved"], var["grains_moved"])
