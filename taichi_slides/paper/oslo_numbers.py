"""The numbers of the 1D Oslo control (`taichi_slides.paper.oslo`): the distributions by the
project's analysis, the mean slope and its finite-size trend, the exact checks, and the
comparison with the published values.  Compute only: reads run files and samples, returns
plain data.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from scipy.optimize import curve_fit

from taichi_slides.analysis import Estimate

# Published values (docs/MODEL.md, "When the critical slope is redrawn"): Christensen et al.
# 1996 and Grassberger, Dhar and Mohanty 2016 for the Oslo model's avalanche size (our mass).
PUBLISHED = {"slope": 1.733, "D_mass": 2.25, "tau_mass": 1.55}
BATCHES = 8          # batch means per replica for the slope's error
MASS_BATCH_L2 = 10.0  # ... and the mean mass per grain's batches, in units of L^2 grains
MIN_MASS_BATCHES = 5
AGREE_SIGMAS = 2.0   # a measured value agrees with a published one within this many total errors


def integrated_time(series: np.ndarray) -> float:
    """The integrated autocorrelation time (in samples) of one series, summed to the first
    non-positive autocorrelation (the initial-positive-sequence cut)."""
    x = np.asarray(series, float) - np.mean(series)
    n = x.size
    var = float(x @ x) / n
    if var == 0:
        return 0.5
    tau = 0.5
    for k in range(1, n // 2):
        c = float(x[:-k] @ x[k:]) / (n - k) / var
        if c <= 0:
            break
        tau += c
    return tau


def slope_estimate(sample: Mapping[str, Any]) -> dict[str, Any]:
    """<h(0)> / L (the mean slope, exactly, in 1D) with its batch-mean error; the samples'
    integrated autocorrelation time says whether the batches are long enough."""
    top = np.asarray(sample["top"], float)
    L = int(sample["L"])
    z = top / L
    R, S = z.shape
    use = (S // BATCHES) * BATCHES
    means = z[:, :use].reshape(R, BATCHES, -1).mean(axis=2).reshape(-1)
    tau = float(np.mean([integrated_time(row) for row in z]))
    batch = use // BATCHES
    return {"L": L, "slope": Estimate(float(z.mean()), float(means.std(ddof=1) / np.sqrt(means.size)), 0.0).to_dict(),
            "tau_int_samples": tau, "batch_samples": batch, "batches_long": bool(batch >= 10 * tau),
            "every": int(sample["every"]), "samples": int(S), "replicas": int(R),
            "identity_records": int(sample["identity_grains"]), "identity_broken": int(sample["identity_broken"]),
            "wall_seconds": float(sample["wall_seconds"])}


def _power(L, z_inf, a, omega):
    return z_inf - a * np.power(L, -omega)


def slope_extrapolation(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """z(L) = z_inf - a L^-omega, weighted least squares on every L, omega free; the sys error
    is the change of z_inf when the smallest L is left out (corrections beyond the leading one)."""
    L = np.array([r["L"] for r in rows], float)
    z = np.array([r["slope"]["value"] for r in rows])
    e = np.array([max(r["slope"]["stat"], 1e-9) for r in rows])
    if L.size < 4:
        return None

    def fit(mask):
        p, cov = curve_fit(_power, L[mask], z[mask], p0=(z[-1] + 0.02, 1.0, 0.5), sigma=e[mask],
                           absolute_sigma=True, maxfev=20000)
        return p, np.sqrt(np.diag(cov))
    try:
        p, perr = fit(np.ones(L.size, bool))
        chi2 = float((((z - _power(L, *p)) / e) ** 2).sum())
        sys = 0.0
        if L.size >= 5:
            q, _ = fit(L > L.min())
            sys = abs(float(q[0] - p[0]))
    except (RuntimeError, ValueError):
        return None
    return {"z_inf": Estimate(float(p[0]), float(perr[0]), sys).to_dict(),
            "a": float(p[1]), "omega": Estimate(float(p[2]), float(perr[2]), 0.0).to_dict(),
            "chi2": chi2, "dof": int(L.size - 3),
            "how": "z(L) = z_inf - a L^-omega, weighted least squares over every L, omega free; "
                   "sys: z_inf without the smallest L"}


def agreement(measured: Mapping[str, Any] | None, published: float) -> dict[str, Any] | None:
    if not measured or measured.get("value") is None:
        return None
    err = float(measured.get("error") or np.hypot(measured.get("stat") or 0, measured.get("sys") or 0))
    z = (measured["value"] - published) / max(err, 1e-12)
    return {"published": published, "distance": float(z), "agrees": bool(abs(z) <= AGREE_SIGMAS)}


def analyse(files: Mapping[int, str], samples: Mapping[int, Mapping[str, Any]]) -> dict[str, Any]:
    """Everything the report needs: the distributions' analysis (`scsm_numbers.analyse_config`,
    nothing dropped: the transient was long), per-L exact checks, the slope and its trend."""
    from taichi_slides.paper.scsm_numbers import analyse_config, costs
    from taichi_slides.recorder import read_run
    cfg = analyse_config(dict(files), discard=0.0)
    checks = []
    for L, path in sorted(files.items()):
        d = read_run(path)
        mass = d.records["mass"].astype(np.float64)
        # batches of MASS_BATCH_L2 L^2 grains, long against the chain's memory (its content, about
        # 0.87 L^2 grains, turns over in about that many); at least MIN_MASS_BATCHES per chain, shorter
        # where the record is not long enough (then flagged)
        size = max(1, int(MASS_BATCH_L2 * L * L))
        nb = max(MIN_MASS_BATCHES, mass.shape[1] // size)
        n = (mass.shape[1] // nb) * nb
        per = mass[:, :n].reshape(mass.shape[0], nb, -1).mean(axis=2).reshape(-1)
        m = Estimate(float(mass.mean()), float(per.std(ddof=1) / np.sqrt(per.size)), 0.0)
        checks.append({"L": int(L), "mean_mass": m.to_dict(), "batch_grains": int(n // nb),
                       "batches_long": bool(n // nb >= MASS_BATCH_L2 * L * L),
                       "mass_over_L_z": float((m.value - L) / max(m.stat, 1e-12)),
                       "side_outflow": int(d.records["outflow_side"].sum()),
                       "steady": cfg["per_L"][L]["steady"]})
    slope_rows = [slope_estimate(samples[L]) for L in sorted(samples)]
    trend = slope_extrapolation(slope_rows)
    fss_mass = cfg["fss"].get("mass") if cfg.get("fss") else None
    D = fss_mass.get("D") if fss_mass else None
    tau = fss_mass.get("tau") if fss_mass else None
    moments = cfg["moments"].get("mass")
    return {"config": cfg, "checks": checks, "slope": slope_rows, "slope_trend": trend,
            "mass": {"D": D, "tau": tau, "moments_D": moments["D"] if moments else None,
                     "verdict": fss_mass.get("verdict") if fss_mass else None},
            "compare": {"slope": agreement(trend["z_inf"] if trend else None, PUBLISHED["slope"]),
                        "D_mass": agreement(D, PUBLISHED["D_mass"]),
                        "tau_mass": agreement(tau, PUBLISHED["tau_mass"])},
            "published": PUBLISHED, "cost": costs({(0.5, 3, L): f for L, f in files.items()})}
