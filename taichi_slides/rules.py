"""The toppling rule of one site for one synchronous step (docs/MODEL.md, "Relaxation").

Both engines call `decide`; it reads heights at time t only and returns how
many grains the site sends to its left and right downward neighbours.  This
is the only place where the physics of a toppling lives (docs/MODEL.md).
"""
import taichi as ti

from . import rng
from .config import DISORDERS

# site: a fresh rule-(i) draw per site and step; global: one draw per step, shared by every site
DISORDER_SITE, DISORDER_GLOBAL = DISORDERS
# Rule (i) at the given mu0, a compile-time switch: drawn (0 < mu0 < 1), or certain, where no
# draw can change the outcome: mu0 = 1 always fires (Dhar-Ramaswamy), mu0 = 0 never does.
RULE_I_DRAWN, RULE_I_ALWAYS, RULE_I_NEVER = "drawn", "always", "never"


def rule_i_mode(mu0_threshold: int) -> str:
    """RULE_I_ALWAYS when every uniform k in 0 .. 2**32 - 1 is < mu0_threshold, RULE_I_NEVER
    when none is, else RULE_I_DRAWN (config.ModelConfig.mu0_threshold)."""
    if mu0_threshold >= 2**32:
        return RULE_I_ALWAYS
    return RULE_I_NEVER if mu0_threshold <= 0 else RULE_I_DRAWN

# What a site sees at time t: its height and its two downward neighbours'.
# Sinks are passed as height 0 with `*_is_sink = 1`; `same_site` is 1 when both
# downward neighbours are one site (periodic W = 1).
Neighbourhood = ti.types.struct(h=ti.i32, h_left=ti.i32, h_right=ti.i32,
                                left_is_sink=ti.i32, right_is_sink=ti.i32, same_site=ti.i32)


@ti.func
def is_unstable(h: ti.i32, h_left: ti.i32, h_right: ti.i32, hc: ti.i32, sigma_c: ti.i32) -> ti.i32:
    """Could the site topple this step?  (h >= hc, or a slope >= sigma_c.)"""
    return ti.i32((h >= hc) or (h - h_left >= sigma_c) or (h - h_right >= sigma_c))


@ti.func
def slope_possible(h: ti.i32, sigma_c: ti.i32) -> ti.i32:
    """Can a slope of this site reach sigma_c?  Only if h >= sigma_c, because every
    neighbour height (sinks read 0) is >= 0.  Lets callers skip reading the
    neighbours' heights: with h < sigma_c, rule (ii) cannot fire whatever they are."""
    return ti.i32(h >= sigma_c)


@ti.func
def decide(v: ti.template(), p: ti.template(), disorder: ti.template(), rule_i: ti.template(),
           step_k: ti.u64, site: ti.i32):
    """Grains (to_left, to_right, d) sent by a candidate site with neighbourhood `v`.

    p: the run parameters (hc, sigma_c, mu0_threshold are used here).
    disorder: DISORDER_SITE or DISORDER_GLOBAL, compiled in.
    rule_i: RULE_I_DRAWN, or RULE_I_ALWAYS / RULE_I_NEVER (`rule_i_mode`), compiled in: these
    skip the draw, whose outcome is then certain (the records do not change).
    d = 1 if rule (i) fired (the to_left = to_right = 1 grains it sent are included).
    """
    # Rule (i), stochastic diffusion: one grain to each downward neighbour.
    draw_site = ti.u64(site)
    if ti.static(disorder == DISORDER_GLOBAL):
        draw_site = ti.u64(rng.GLOBAL_SITE)
    d = 0
    if ti.static(rule_i == RULE_I_DRAWN):
        u_bits = ti.i64(rng.site_draw(step_k, draw_site, 0) >> ti.u64(32))
        # u < mu0 with u = u_bits / 2**32; sites with h < hc draw nothing (the value is unused)
        d = ti.i32(v.h >= p.hc) * ti.i32(u_bits < p.mu0_threshold)
    elif ti.static(rule_i == RULE_I_ALWAYS):
        d = ti.i32(v.h >= p.hc)
    # Rule (ii), deterministic slope, on the local view after rule (i).
    own = v.h - 2 * d
    left = 0 if v.left_is_sink else v.h_left + d
    right = 0 if v.right_is_sink else v.h_right + d
    if v.same_site:  # one physical neighbour receives both shares
        left = v.h_left + 2 * d
        right = left
    to_left = d
    to_right = d
    draw = 0
    while (own - left >= p.sigma_c) or (own - right >= p.sigma_c):
        go_left = own - left > own - right
        if own - left == own - right:  # tie: a fair coin from the site's own stream
            draw += 1
            go_left = (rng.site_draw(step_k, ti.u64(site), draw) >> ti.u64(63)) == ti.u64(0)
        own -= 1
        if go_left:
            to_left += 1
            if not v.left_is_sink:
                left += 1
        else:
            to_right += 1
            if not v.right_is_sink:
                right += 1
        if v.same_site:
            left = v.h_left + to_left + to_right
            right = left
    return to_left, to_right, d
