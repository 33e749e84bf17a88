"""The toppling rule of one site for one synchronous step (docs/MODEL.md, "Relaxation").

Both engines call `decide`; it reads heights at time t only and returns how
many grains the site sends to its left and right downward neighbours.  This
is the only place where the physics of a toppling lives (docs/MODEL.md).

Both models share it (docs/MODEL.md, "A second model"): they differ in one decision,
compiled in as the `rule_i` switch: whether rule (i) is on (tadic), and what sets the
critical slope of this step: sigma_c always (tadic), or a draw between the loose
sigma_1 and the firm sigma_2 (scsm, RULE_SLOPE_DRAWN).  scsm at p = 0 or p = 1 draws
nothing (the slope is certain): it is the tadic rule at mu0 = 0 with sigma_c = sigma_2
or sigma_1, and runs that very kernel (`kernel_rule`).

scsm's second rule, `redraw = toppling` (RULE_SLOPE_HELD, `topple_held`), is the Oslo type:
each site holds its threshold until it topples; a toppling moves one grain and redraws it.
"""
from typing import NamedTuple

import taichi as ti

from . import rng
from .config import DISORDERS

# site: a fresh rule-(i) draw per site and step; global: one draw per step, shared by every site
DISORDER_SITE, DISORDER_GLOBAL = DISORDERS
# Rule (i) at the given mu0, a compile-time switch: drawn (0 < mu0 < 1), or certain, where no
# draw can change the outcome: mu0 = 1 always fires (Dhar-Ramaswamy), mu0 = 0 never does.
RULE_I_DRAWN, RULE_I_ALWAYS, RULE_I_NEVER = "drawn", "always", "never"
# scsm with 0 < p < 1: rule (i) off, the critical slope drawn per candidate and step.
RULE_SLOPE_DRAWN = "slope_drawn"
# scsm with redraw = toppling and 0 < p < 1: each site holds its critical slope (its threshold,
# part of the state) until it topples; a toppling moves one grain and redraws it (`topple_held`).
RULE_SLOPE_HELD = "slope_held"
# `decide`'s last value when the site's threshold stays as it is
KEEP_THRESHOLD = -1
# scsm: rule (i) is off; a critical height no pile reaches (heights stay < 2**30) says so
# to the candidate predicates without a switch.
NO_HC = 2**31 - 1


def rule_i_mode(mu0_threshold: int) -> str:
    """RULE_I_ALWAYS when every uniform k in 0 .. 2**32 - 1 is < mu0_threshold, RULE_I_NEVER
    when none is, else RULE_I_DRAWN (config.ModelConfig.mu0_threshold)."""
    if mu0_threshold >= 2**32:
        return RULE_I_ALWAYS
    return RULE_I_NEVER if mu0_threshold <= 0 else RULE_I_DRAWN


class KernelRule(NamedTuple):
    """How a ModelConfig enters the kernels: the compile-time switch and the run-time
    values of `workspace.RunParams` it sets."""
    mode: str        # RULE_I_DRAWN | RULE_I_ALWAYS | RULE_I_NEVER | RULE_SLOPE_DRAWN
    threshold: int   # the draw-0 threshold: rule (i)'s mu0, or scsm's p (config._threshold)
    hc: int          # critical height of rule (i) (NO_HC: off)
    sigma_c: int     # the critical slope (scsm: the firm one, or the certain one)
    sigma_1: int     # the smallest critical slope: no site moves by rule (ii) below it


def kernel_rule(config, reference: bool = False) -> KernelRule:
    """The rule of `config` for the kernels.  reference: the dense stepper's, which always
    draws (no certain-outcome shortcut), so that it checks the fast engine's shortcut."""
    if config.model == "scsm":
        thr = config.p_threshold
        if config.held_thresholds:
            # every p: a given state may hold both thresholds even where p makes the next draw
            # certain (an earlier run's final state), and each site keeps its own until it
            # topples (the draw's outcome is then certain: u < 0 never, u < 2**32 always)
            return KernelRule(RULE_SLOPE_HELD, thr, NO_HC, config.sigma_2, config.sigma_1)
        if reference or 0 < thr < 2**32:
            return KernelRule(RULE_SLOPE_DRAWN, thr, NO_HC, config.sigma_2, config.sigma_1)
        # certain: the deterministic critical-slope model, i.e. tadic at mu0 = 0
        sigma = config.sigma_1 if thr >= 2**32 else config.sigma_2
        return KernelRule(RULE_I_NEVER, thr, NO_HC, sigma, sigma)
    mode = RULE_I_DRAWN if reference else rule_i_mode(config.mu0_threshold)
    return KernelRule(mode, config.mu0_threshold, config.hc, config.sigma_c, config.sigma_c)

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
    neighbours' heights: with h < sigma_c, rule (ii) cannot fire whatever they are.
    (Callers pass the smallest critical slope, p.sigma_1: scsm's loose one.)"""
    return ti.i32(h >= sigma_c)


@ti.func
def topple_held(v: ti.template(), theta: ti.i32, p: ti.template(), step_k: ti.u64, site: ti.i32):
    """redraw = toppling (docs/MODEL.md, "When the critical slope is redrawn"): the site topples
    when its larger downward slope (a sink reads 0) is >= its threshold theta.  A toppling
    moves ONE grain down the steeper slope (a tie: a coin, draw 1 of the site's stream), then
    the site draws its next threshold (draw 0): loose (sigma_1) when u < p, else firm.
    Returns (to_left, to_right, loose_next); loose_next is KEEP_THRESHOLD when it did not topple."""
    left = 0 if v.left_is_sink else v.h_left
    right = 0 if v.right_is_sink else v.h_right
    to_left = 0
    to_right = 0
    loose_next = KEEP_THRESHOLD
    if ti.max(v.h - left, v.h - right) >= theta:
        go_left = left < right
        if left == right:  # a tie (also the one site below of W = 1): a fair coin
            go_left = (rng.site_draw(step_k, ti.u64(site), 1) >> ti.u64(63)) == ti.u64(0)
        to_left = ti.i32(go_left)
        to_right = 1 - to_left
        u_bits = ti.i64(rng.site_draw(step_k, ti.u64(site), 0) >> ti.u64(32))
        loose_next = ti.i32(u_bits < p.mu0_threshold)
    return to_left, to_right, loose_next


@ti.func
def decide(v: ti.template(), p: ti.template(), disorder: ti.template(), rule_i: ti.template(),
           step_k: ti.u64, site: ti.i32):
    """Grains (to_left, to_right, d) sent by a candidate site with neighbourhood `v`
    (rule (i) and the per-step rules; `topple_held` is redraw = toppling's).

    p: the run parameters (hc, sigma_c, sigma_1, threshold are used here).
    disorder: DISORDER_SITE or DISORDER_GLOBAL, compiled in.
    rule_i: RULE_I_DRAWN, or RULE_I_ALWAYS / RULE_I_NEVER (`rule_i_mode`), compiled in: these
    skip the draw, whose outcome is then certain (the records do not change); or
    RULE_SLOPE_DRAWN (scsm): rule (i) off, and draw 0 chooses this step's critical slope.
    d = 1 if rule (i) fired (the to_left = to_right = 1 grains it sent are included).
    """
    # Rule (i), stochastic diffusion: one grain to each downward neighbour.
    draw_site = ti.u64(site)
    if ti.static(disorder == DISORDER_GLOBAL):
        draw_site = ti.u64(rng.GLOBAL_SITE)
    d = 0
    sigma = p.sigma_c  # this step's critical slope
    if ti.static(rule_i == RULE_I_DRAWN):
        u_bits = ti.i64(rng.site_draw(step_k, draw_site, 0) >> ti.u64(32))
        # u < mu0 with u = u_bits / 2**32; sites with h < hc draw nothing (the value is unused)
        d = ti.i32(v.h >= p.hc) * ti.i32(u_bits < p.mu0_threshold)
    elif ti.static(rule_i == RULE_I_ALWAYS):
        d = ti.i32(v.h >= p.hc)
    elif ti.static(rule_i == RULE_SLOPE_DRAWN):
        # scsm: the loose slope sigma_1 when u < p, else the firm sigma_c = sigma_2 (draw 0, in
        # rule (i)'s place); sites with both slopes < sigma_1 draw nothing (the value is unused)
        u_bits = ti.i64(rng.site_draw(step_k, draw_site, 0) >> ti.u64(32))
        if u_bits < p.mu0_threshold:
            sigma = p.sigma_1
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
    while (own - left >= sigma) or (own - right >= sigma):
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
