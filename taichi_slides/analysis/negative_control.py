"""The negative control of the transition study (issue 32, section 1): a synthetic *critical
phase*, where a method must find no transition.

Validation code, not the user's run path: pure NumPy.  At every p of [P_LO, P_HI] (the
sandpile's mu0 in [0.7, 1], where nobody claims a transition) the avalanche lengths follow a
power law whose exponent changes smoothly with p, cut at L as the sandpile's length is:
  l = min(L, floor(U^(-1 / (tau(p) - 1)))),  U uniform in (0, 1],
so P(l >= m) = m^-(tau - 1) exactly for m <= L, tau(p) = TAU_LO + (TAU_HI - TAU_LO) (p - P_LO) /
(P_HI - P_LO) (1.25 .. 1.5, the range of the sandpile's tau_l).  Every ratio is then
L-independent (up to lattice corrections for the moments) while its value moves with p:
exactly the case where a spanning probability times a fixed power of L crosses at a false
"critical point" (wherever tau(p) - 1 equals that power).  The bulk density b has mean 1/2 and
variance s(p)^2 / V with a peak of s^2 at P_PEAK that neither grows nor drifts with L, so a
susceptibility has an L-independent peak: a method must not read a peak as a transition.
Results are a pure function of (parameters, seed): numpy's Generator, (L, p) in order.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

P_LO, P_HI = 0.7, 1.0
TAU_LO, TAU_HI = 1.25, 1.5
P_PEAK = 0.85


def tau_of(p) -> np.ndarray:
    return TAU_LO + (TAU_HI - TAU_LO) * (np.asarray(p, float) - P_LO) / (P_HI - P_LO)


def chi_of(p) -> np.ndarray:
    """The exact susceptibility s(p)^2 = V var(b), the same at every L: a peak at P_PEAK."""
    return 1.0 + 2.0 * np.exp(-((np.asarray(p, float) - P_PEAK) / 0.05) ** 2)


def critical_phase(Ls: Sequence[int], p: Sequence[float], samples: int, seed: int
                   ) -> tuple[dict[int, list[np.ndarray]], dict[int, list[np.ndarray]]]:
    """(lengths, bulk): per L, one independent array of `samples` values per p (as the
    sandpile's runs, one per mu0).  The bulk volume is L * L / 2 (rows L/4 .. 3L/4)."""
    rng = np.random.default_rng(seed)
    lengths: dict[int, list[np.ndarray]] = {}
    bulk: dict[int, list[np.ndarray]] = {}
    for L in Ls:
        lengths[int(L)], bulk[int(L)] = [], []
        for t, s2 in zip(tau_of(p), chi_of(p)):
            u = 1.0 - rng.random(samples)                         # (0, 1]: no infinite length
            lengths[int(L)].append(np.minimum(L, np.floor(u ** (-1.0 / (t - 1.0)))).astype(np.int64))
            bulk[int(L)].append(0.5 + np.sqrt(s2 / (L * L / 2)) * rng.standard_normal(samples))
    return lengths, bulk
