"""Whether a finite-size extrapolation converged, and the scaling verdict as an equivalence test
(issue 29, §§3-4; docs/analysis.md, "Exact bounds, convergence and the equivalence verdict").

Works on the local values of `fss` (their bootstrap rows) and its extrapolations, by duck typing:
`Local` has L and curvature, an extrapolation has value (an Estimate) and rows.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .bootstrap import Estimate, _std

OMEGA_LO = 0.5    # the low end of fss.OMEGA_BRACKET, the default slowest correction

VERDICT_RULE = ("an equivalence test against c_paper, the curvature the same estimator finds on the paper's "
                "sizes (L = 12 .. 192 at mu0 = 0.7): simple FSS only when |c_inf| + 2 total errors < "
                "|c_paper| / 2; multifractal when c_inf is more than 3 total errors from 0, has c_paper's sign "
                "and |c(L)| does not fall over the last three pairs (a fall: |c| drops by more than 2 errors of "
                "the difference); otherwise undecided, with the L that would decide it at the measured rate "
                "of change of c(L)")


def _decider(pairs: Sequence[Local], c_rows: np.ndarray | None, c_paper: Estimate | None) -> str:
    """The L that would decide an undecided verdict, at the measured rate of change of c(L):
    d c / d ln L from the last three pairs (two where there are two), its stat from the replicates.
    Moving towards 0: the L where c(L) reaches |c_paper| / 4 (inside the simple-FSS margin
    with room for 2 errors of |c_paper| / 8); moving away: the L where |c(L)| reaches |c_paper|
    (the paper's own effect).  No measurable rate: statistics at the present L decide it."""
    if c_paper is None or not np.isfinite(c_paper.value) or c_paper.value == 0:
        return "no c_paper margin to decide against"
    last = pairs[-3:] if len(pairs) >= 3 else pairs[-2:]
    if c_rows is None:
        return "no replicates of c(L) given: no rate of change"
    if len(last) < 2:
        return "one pair: no rate of change"
    x = np.log([np.sqrt(p.L[0] * p.L[-1]) for p in last])
    y = c_rows[:, -len(last):]
    r = np.polyfit(x, y.T, 1)[0]                                      # (R + 1,)
    rate, sd = float(r[0]), float(_std(r[1:]))
    c_last, m = float(y[0, -1]), abs(c_paper.value)
    if not abs(rate) > 2 * sd:
        return (f"c(L) does not move measurably (dc/dlnL = {rate:.2g} +- {sd:.2g}): smaller errors at the present "
                f"L decide it, not a larger L")
    towards = c_last * rate < 0
    target = m / 4 if towards else m
    if (abs(c_last) <= target) if towards else (abs(c_last) >= target):
        return f"c(L) = {c_last:.3g} is already past {target:.3g}: smaller errors at the present L decide it"
    L_star = float(np.exp(x[-1] + (abs(c_last) - target) / abs(rate))) if towards else \
        float(np.exp(x[-1] + (target - abs(c_last)) / abs(rate)))
    where = f"L ~ {L_star:.3g}" if L_star < 1e7 else "L beyond 10^7"
    return (f"at dc/dlnL = {rate:.2g} +- {sd:.2g}, c(L) reaches {'|c_paper| / 4' if towards else '|c_paper|'} "
            f"= {target:.3g} at {where}")


def scaling_verdict(c_inf: Estimate, pairs: Sequence[Local], c_paper: Estimate | None = None,
                    c_rows: np.ndarray | None = None) -> tuple[str, str]:
    """VERDICT_RULE: an equivalence test against the paper's curvature c_paper (issue 29).

    simple FSS only when |c_inf| + 2 total errors < |c_paper| / 2 (the curvature the paper
    saw is shown to be at most half a finite-size effect); multifractal when c_inf is more
    than 3 total errors from 0, has c_paper's sign and |c(L)| does not fall over the last
    three pairs; otherwise undecided, with the L that would decide it (`_decider`).
    Without c_paper (a family the paper never measured) simple FSS cannot be shown, and
    multifractal drops the sign condition."""
    if not np.isfinite(c_inf.value) or not np.isfinite(c_inf.error) or c_inf.error <= 0:
        return "undecided", "the extrapolated curvature has no finite error"
    z = abs(c_inf.value) / c_inf.error
    upper = abs(c_inf.value) + 2 * c_inf.error
    have = c_paper is not None and np.isfinite(c_paper.value)
    if have and upper < abs(c_paper.value) / 2:
        return "simple FSS", (f"|c_inf| + 2 errors = {upper:.3g} < |c_paper| / 2 = {abs(c_paper.value) / 2:.3g} "
                              f"(c_inf = {c_inf.value:.3g} +- {c_inf.error:.2g})")
    if z > 3:
        same = (not have) or np.sign(c_inf.value) == np.sign(c_paper.value)
        if len(pairs) < 3:
            why = f"{len(pairs)} pairs cannot show whether |c(L)| falls over the last three"
        elif not same:
            why = f"c_inf has the sign opposite to c_paper = {c_paper.value:.3g}"
        else:
            a, b = pairs[-3].curvature, pairs[-1].curvature
            drop = abs(a.value) - abs(b.value)
            if drop > 2 * np.hypot(a.error, b.error):
                why = f"|c(L)| falls over the last three pairs ({abs(a.value):.3g} -> {abs(b.value):.3g})"
            else:
                extra = "" if have else " (no c_paper: sign not checked)"
                return "multifractal", (f"c_inf = {c_inf.value:.3g} is {z:.1f} total errors from 0 (> 3), "
                                        f"|c(L)| does not fall over the last three pairs{extra}")
        return "undecided", f"c_inf is {z:.1f} total errors from 0, but {why}; {_decider(pairs, c_rows, c_paper)}"
    if not have:
        return "undecided", (f"c_inf = {c_inf.value:.3g} +- {c_inf.error:.2g} ({z:.1f} errors from 0), |c_inf| + 2 "
                             f"errors = {upper:.3g}: no c_paper margin to show simple FSS against")
    return "undecided", (f"c_inf = {c_inf.value:.3g} +- {c_inf.error:.2g} ({z:.1f} errors from 0): |c_inf| + 2 "
                         f"errors = {upper:.3g} against |c_paper| / 2 = {abs(c_paper.value) / 2:.3g}; "
                         f"{_decider(pairs, c_rows, c_paper)}")


CONVERGE_SIGMAS = 2.0    # a step, or an extrapolation against the trend, counts beyond this many stat errors
CONVERGE_RULE = ("converged when three or more pairs show the last local values settle: the last two steps "
                 "are either both within 2 stat errors of 0 (and the extrapolation within 2 errors of the last "
                 "value), or of one sign and shrinking as the correction allows (|s2| <= 2^-omega_lo |s1| within "
                 "2 errors, omega_lo the low end of the omega range), with the extrapolation on the side the "
                 "trend points to (not against it by more than 2 stat errors of the difference). Otherwise not "
                 "converged: quoted as a bound (the last local value, with its direction) where the values move "
                 "one way, else as the range of the last local values")


@dataclass(frozen=True)
class Convergence:
    """Whether an extrapolated exponent converged, and how to quote it (`convergence`)."""

    converged: bool
    last_local: Estimate
    direction: int                        # +1 still rising, -1 still falling, 0 neither
    report: str                           # "1.447 ± 0.005 ± 0.009", ">= 1.383 (still rising)", "in [a, b]"
    reason: str
    bound: float | None = None            # the last local value, where quoted as a bound
    range: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"converged": bool(self.converged), "last_local": self.last_local.to_dict(),
                "direction": int(self.direction), "report": self.report, "convergence": self.reason,
                "bound": self.bound, "range": None if self.range is None else list(self.range)}


def convergence(rows: np.ndarray, last_local: Estimate, ext: Extrapolation,
                omega_lo: float = OMEGA_LO, name: str = "X") -> Convergence:
    """CONVERGE_RULE on the local values of the pairs (rows: (R + 1, n_pairs), central then
    replicates, the same replicates as ext.rows) and their extrapolation ext."""
    v, b = rows[0], rows[1:]
    n = v.size
    steps = np.diff(v)
    sd = _std(np.diff(b, axis=1)) if n > 1 else np.zeros(0)
    sig = np.abs(steps) > CONVERGE_SIGMAS * sd
    tail = slice(max(0, n - 3), n)
    lo, hi = float(np.min(v[tail])), float(np.max(v[tail]))
    last = float(v[-1])
    X = ext.value
    dev = X.value - last
    dev_sd = float(_std(ext.rows[1:] - b[:, -1])) if ext.rows is not None else X.stat
    s_last = steps[-2:] if n >= 3 else steps
    sig_last = sig[-2:] if n >= 3 else sig
    signs = {int(np.sign(x)) for x, g in zip(s_last, sig_last) if g}
    direction = signs.pop() if len(signs) == 1 else 0
    fmt = f"{X.value:.3f} ± {X.stat:.3f} ± {X.sys:.3f}"

    def verdict(ok, why):
        if ok:
            return Convergence(True, last_local, direction, fmt, why)
        if direction:
            word = "still rising" if direction > 0 else "still falling"
            return Convergence(False, last_local, direction,
                               f"{name} {'>=' if direction > 0 else '<='} {last:.3f} ({word})", why, bound=last)
        return Convergence(False, last_local, 0, f"{name} in [{lo:.3f}, {hi:.3f}] (range of the last local values)",
                           why, range=(lo, hi))

    if n < 3:
        return verdict(False, f"{n} pairs: one step cannot show that the local values settle")
    steps_txt = ", ".join(f"{x:+.4f}" for x in s_last)
    if len({int(np.sign(x)) for x, g in zip(s_last, sig_last) if g}) > 1:
        return verdict(False, f"the values do not move one way (steps {steps_txt})")
    span_sd = float(_std(b[:, -1] - b[:, max(0, n - 3)]))
    if not sig_last.any() and abs(v[-1] - v[max(0, n - 3)]) > CONVERGE_SIGMAS * span_sd:
        direction = int(np.sign(v[-1] - v[max(0, n - 3)]))   # each step within noise, their sum not
        return verdict(False, f"each of the last steps ({steps_txt}) is within noise, but together they move "
                              f"{v[-1] - v[max(0, n - 3)]:+.4f}, beyond {CONVERGE_SIGMAS:g} errors")
    if not sig_last.any():
        tol = CONVERGE_SIGMAS * float(np.hypot(dev_sd, X.sys))
        if abs(dev) <= tol:
            return verdict(True, f"the last steps ({steps_txt}) are within noise and the extrapolation within "
                                 f"{CONVERGE_SIGMAS:g} errors of the last value")
        return verdict(False, f"the last steps are within noise, but the extrapolation lies {dev:+.4f} from the "
                              f"last value")
    r = 2.0 ** -omega_lo
    s1, s2 = np.abs(s_last)
    e = float(np.hypot(sd[-1], r * sd[-2]))
    if s2 - r * s1 > CONVERGE_SIGMAS * e:
        grow = "grow" if s2 > s1 else "do not shrink as L^-omega with omega >= " + f"{omega_lo:g}"
        return verdict(False, f"the steps {grow} (steps {steps_txt})")
    if dev * direction < -CONVERGE_SIGMAS * dev_sd:
        return verdict(False, f"the extrapolation {X.value:.4f} lands against the trend (last local {last:.4f}, "
                              f"steps {steps_txt})")
    return verdict(True, f"steps {steps_txt} shrink as the correction allows and the extrapolation lies on the "
                         f"trend's side")


