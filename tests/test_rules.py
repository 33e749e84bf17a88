"""Hand-worked checks of the toppling rule of one site (rules.decide)."""
import numpy as np
import taichi as ti

from taichi_slides import rng
from taichi_slides import ModelConfig
from taichi_slides.rules import (DISORDER_GLOBAL, DISORDER_SITE, RULE_I_ALWAYS, RULE_I_DRAWN, RULE_I_NEVER,
                                 Neighbourhood, decide, rule_i_mode)
from taichi_slides.workspace import RunParams

_out = {}


def run_decide(h, hl, hr, left_sink=0, right_sink=0, same=0, hc=2, sigma_c=8, mu0=1.0,
               disorder=DISORDER_SITE, step_k=12345, site=7, rule_i=RULE_I_DRAWN):
    if "f" not in _out:
        _out["f"] = ti.field(ti.i32, shape=3)

        @ti.kernel
        def k(v: Neighbourhood, p: RunParams, disorder: ti.template(), rule_i: ti.template(), step_k: ti.u64,
              site: ti.i32):
            a, b, d = decide(v, p, disorder, rule_i, step_k, site)
            _out["f"][0] = a
            _out["f"][1] = b
            _out["f"][2] = d
        _out["k"] = k
    thr = min(2**32, int(np.floor(mu0 * 2**32)))
    view = Neighbourhood(h=h, h_left=hl, h_right=hr, left_is_sink=left_sink, right_is_sink=right_sink,
                         same_site=same)
    params = RunParams(seed=0, mu0_threshold=thr, hc=hc, sigma_c=sigma_c, sigma_1=sigma_c, memory=1, column=-1)
    _out["k"](view, params, disorder, rule_i, step_k, site)
    return tuple(int(v) for v in _out["f"].to_numpy())


def test_below_hc_and_flat_slopes_does_nothing():
    assert run_decide(1, 0, 0) == (0, 0, 0)


def test_rule_i_alone_sends_one_grain_each_way():
    # h = 2 >= hc, mu0 = 1: d = 1; local view own 0, neighbours 1 and 1, no slope move
    assert run_decide(2, 0, 0) == (1, 1, 1)
    assert run_decide(7, 5, 5, sigma_c=8) == (1, 1, 1)


def test_mu0_zero_never_diffuses():
    for step_k in range(200):
        assert run_decide(5, 4, 4, mu0=0.0, step_k=step_k)[2] == 0


def test_rule_ii_alone_moves_down_the_steeper_slope():
    # mu0 = 0: only the slope rule.  h = 9, left 0, right 2, sigma_c = 4.
    # slopes (9, 7) -> left: own 8, L 1;  (7, 6) -> left: own 7, L 2;  (5, 5) tie:
    #   coin left:  own 6, L 3, slopes (3, 4) -> right: own 5, R 3, slopes (2, 2) stable;
    #   coin right: own 6, R 3, slopes (4, 3) -> left:  own 5, L 3, slopes (2, 2) stable.
    # Either way three grains go left and one right.
    for step_k in range(8):
        assert run_decide(9, 0, 2, sigma_c=4, mu0=0.0, hc=100, step_k=step_k) == (3, 1, 0)


def test_rule_ii_without_tie_is_exact():
    # h = 6, left 0, right 3, sigma_c = 3, no diffusion (h < hc).
    # slopes (6, 3): left -> own 5, left 1; slopes (4, 2): left -> own 4, left 2;
    # slopes (2, 1): stable.  Two grains to the left, none to the right.
    assert run_decide(6, 0, 3, sigma_c=3, hc=10, mu0=0.0) == (2, 0, 0)


def test_both_rules_in_one_step():
    # h = 5, left 1, right 0, hc = 2, sigma_c = 2, mu0 = 1.
    # rule (i): own 3, left 2, right 1; slopes (1, 2) -> right: own 2, right 2; slopes (0, 0).
    assert run_decide(5, 1, 0, sigma_c=2, mu0=1.0) == (1, 2, 1)


def test_sink_reads_zero_and_stays_zero():
    # open side on the left: sink at height 0 whatever is passed.  h = 4, sigma_c = 2, no diffusion:
    # slopes (4, 4-3=1) -> left (sink): own 3 (3, 0) -> own 2 (2, -1) -> own 1 (1, -2): stable.
    assert run_decide(4, 99, 3, left_sink=1, sigma_c=2, hc=10, mu0=0.0) == (3, 0, 0)


def test_slope_tie_follows_the_sites_own_coin():
    # h = 4, neighbours 0 and 0, sigma_c = 4, mu0 = 0: slopes (4, 4) tie; after one move the
    # slopes are (2, 3) or (3, 2): stable.  The direction is bit 63 of draw 1 of that site.
    seen = set()
    for step_k in range(64):
        tl, tr, d = run_decide(4, 0, 0, sigma_c=4, hc=10, mu0=0.0, step_k=step_k, site=3)
        expect_left = (rng.site_draw_py(step_k, 3, 1) >> 63) == 0
        assert (tl, tr) == ((1, 0) if expect_left else (0, 1))
        seen.add((tl, tr))
    assert seen == {(1, 0), (0, 1)}  # both outcomes occur


def test_supercritical_site_does_not_topple_when_the_draw_fails():
    mu0 = 0.5
    thr = 2**31
    outcomes = []
    for step_k in range(100):
        u = rng.site_draw_py(step_k, 5, 0) >> 32
        tl, tr, d = run_decide(3, 2, 2, mu0=mu0, step_k=step_k, site=5)
        assert d == (1 if u < thr else 0)
        assert (tl, tr) == ((1, 1) if d else (0, 0))
        outcomes.append(d)
    assert 30 < sum(outcomes) < 70  # a fair coin, within 4 sigma


def test_global_disorder_shares_one_draw_per_step():
    for step_k in range(50):
        ds = {run_decide(3, 0, 0, mu0=0.5, disorder=DISORDER_GLOBAL, step_k=step_k, site=s)[2]
              for s in range(6)}
        assert len(ds) == 1
        u = rng.site_draw_py(step_k, rng.GLOBAL_SITE, 0) >> 32
        assert ds == {1 if u < 2**31 else 0}


def test_same_site_neighbour_gets_both_shares():
    # periodic W = 1: both downward neighbours are one site.  h = 2, nb 0, mu0 = 1, sigma_c = 1:
    # rule (i): own 0, nb 2: slope -2, stable.
    assert run_decide(2, 0, 0, same=1, sigma_c=1) == (1, 1, 1)
    # no diffusion, h = 3, nb 0, sigma_c = 2: the tie repeats; own 3 -> 2 (nb 1) slope 1: stable.
    tl, tr, d = run_decide(3, 0, 0, same=1, sigma_c=2, hc=10, mu0=0.0)
    assert tl + tr == 1 and d == 0


def test_rule_i_mode_is_certain_only_at_mu0_0_and_1():
    assert rule_i_mode(ModelConfig(L=8, mu0=1.0).mu0_threshold) == RULE_I_ALWAYS
    assert rule_i_mode(ModelConfig(L=8, mu0=0.0).mu0_threshold) == RULE_I_NEVER
    for mu0 in (2.0**-32, 0.4, 1 - 2.0**-33, 1 - 1e-12):  # thresholds 1 .. 2**32 - 1: drawn
        assert rule_i_mode(ModelConfig(L=8, mu0=mu0).mu0_threshold) == RULE_I_DRAWN, mu0
    # below 2**-32 the 32-bit draw never fires (threshold 0): certain as well
    assert rule_i_mode(ModelConfig(L=8, mu0=1e-12).mu0_threshold) == RULE_I_NEVER


def test_certain_rule_i_decides_as_the_drawn_rule():
    """The shortcut at mu0 = 1 and 0 (no draw for rule (i)) gives the drawn rule's outcome,
    slope moves and tie draws included, on neighbourhoods where both rules fire."""
    cases = [(1, 0, 0, 0, 0), (2, 0, 0, 0, 0), (3, 2, 2, 0, 0), (9, 0, 2, 0, 0), (6, 0, 3, 0, 0),
             (5, 1, 0, 0, 0), (4, 99, 3, 1, 0), (4, 0, 0, 0, 0), (7, 7, 0, 0, 1), (8, 0, 0, 1, 1)]
    for mu0, mode in ((1.0, RULE_I_ALWAYS), (0.0, RULE_I_NEVER)):
        for h, hl, hr, ls, rs in cases:
            for sigma_c in (2, 3, 4):
                for step_k in range(20):
                    kw = dict(left_sink=ls, right_sink=rs, sigma_c=sigma_c, mu0=mu0, step_k=step_k, site=3)
                    assert run_decide(h, hl, hr, rule_i=mode, **kw) == run_decide(h, hl, hr, **kw)
