"""The numbers of the scsm measurements (`taichi_slides.paper.scsm`): per configuration
(p, sigma_2) and L the distributions with their tau_eff plateaus, P(J), the steady-state
check, the profile per row; across L the moment analysis and the local-in-L analysis.

Compute only: reads the run files, returns plain data; nothing is drawn or written.
Every number comes from `taichi_slides.analysis`, except the two small helpers here
(the steady-state check and the slope per row), which the fast tests check on known input.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from taichi_slides.analysis import AnalysisError, Estimate, mean_per_grain
from taichi_slides.analysis.state import downward_slopes

OBSERVABLES = ("duration", "size", "mass")
# The share of each chain's record analysed as further transient.  The ramp fills its top
# boundary layer slowly (most grains roll off: 1 - <J> ~ 1e-3): measured at p = 0.5, L = 32 the
# mean height rises from 11.42 to 11.70 over the first ~250 000 grains and then fluctuates
# (11.65-11.80), at L = 64 from 21.95 to ~22.07 over ~300 000; the 3 L^2 transient of the plan
# is far shorter, so the first half of every 500 000-grain record is dropped and the steady-state
# check runs on the second half.
DISCARD = 0.5
STEADY_SIGMAS = 3.0      # the halves' mean heights, and <J> against 1, within this many errors
STEADY_BLOCKS = 10       # blocks per chain for the errors of the halves


def height_series(current: np.ndarray, final_heights: np.ndarray) -> np.ndarray:
    """Mean height per site after each grain of one chain, from its outflow J and final state:
    conservation gives C_g = C_N - (N - 1 - g) + sum_{g' > g} J_g' (as `analysis.time_mean_height`)."""
    c = np.asarray(current, np.int64)
    h = np.asarray(final_heights)
    after = np.concatenate([np.cumsum(c[::-1])[::-1][1:], [0]])
    N = c.size
    return (h.sum() - (N - 1 - np.arange(N)) + after) / h.size


def steady_state(current_chains: Sequence[np.ndarray], final_heights: np.ndarray,
                 blocks: int = STEADY_BLOCKS, sigmas: float = STEADY_SIGMAS) -> dict[str, Any]:
    """Is a run stationary?  The mean height of the first half of every chain's record against
    the second half (error: the spread of `blocks` block means per chain in each half), and
    <J> per grain against 1 (block bootstrap); each passes within `sigmas` errors."""
    chains = [np.asarray(c) for c in current_chains]
    h = np.asarray(final_heights)
    if h.ndim == 2:
        h = h[None]
    if len(chains) != h.shape[0]:
        raise AnalysisError(f"{len(chains)} outflow chains but {h.shape[0]} final states")
    first, second = [], []
    for c, hh in zip(chains, h):
        if c.size < 2 * blocks:
            raise AnalysisError(f"a chain of {c.size} grains is too short for {blocks} blocks per half")
        s = height_series(c, hh)
        half = s.size // 2
        for part, out in ((s[:half], first), (s[half:2 * half], second)):
            use = (part.size // blocks) * blocks
            out.extend(part[:use].reshape(blocks, -1).mean(axis=1))
    a, b = np.asarray(first), np.asarray(second)
    diff = float(b.mean() - a.mean())
    se = float(np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size))
    J = mean_per_grain(chains)
    height_ok = abs(diff) <= sigmas * se
    J_ok = abs(J.value - 1.0) <= sigmas * J.error
    return {"first_half": float(a.mean()), "second_half": float(b.mean()), "drift": diff, "drift_se": se,
            "height_ok": bool(height_ok), "J": J.to_dict(), "J_ok": bool(J_ok), "ok": bool(height_ok and J_ok),
            "test": f"|second - first half mean height| <= {sigmas:g} se ({blocks} blocks per chain and half) "
                    f"and |<J> - 1| <= {sigmas:g} errors"}


def moment_error(chains: Sequence[np.ndarray], q: float = 4.0, batches: int = STEADY_BLOCKS * 2) -> float:
    """The relative stat error of <X^q> pooled over chains: the spread of `batches` consecutive
    batch means per chain (each chain's record cut into equal batches)."""
    means = []
    for c in chains:
        x = np.asarray(c, np.float64) ** q
        n = (x.size // batches) * batches
        if n == 0:
            raise AnalysisError(f"a chain of {x.size} records is too short for {batches} batches")
        means.extend(x[:n].reshape(batches, -1).mean(axis=1))
    m = np.asarray(means)
    return float(m.std(ddof=1) / np.sqrt(m.size) / m.mean()) if m.mean() > 0 else float("nan")


def row_slopes(heights: np.ndarray, periodic: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per chain and row: the mean slope h - h_nb over the row's sites and both downward
    neighbours (sinks read 0, MODEL.md), and the mean of the larger of the two (what the
    toppling rule tests).  heights (chains, L, W) -> two (chains, L) arrays."""
    h = np.asarray(heights, np.float64)
    if h.ndim == 2:
        h = h[None]
    R, L, W = h.shape
    s_left, s_right = downward_slopes(h, periodic)
    mean = ((s_left + s_right) / 2).reshape(R, L, W).mean(axis=2)
    larger = np.maximum(s_left, s_right).reshape(R, L, W).mean(axis=2)
    return mean, larger


def _spread(per_chain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over chains (axis 0) and its error from their spread."""
    R = per_chain.shape[0]
    err = per_chain.std(axis=0, ddof=1) / np.sqrt(R) if R > 1 else np.full(per_chain.shape[1:], np.nan)
    return per_chain.mean(axis=0), err


def profile(heights: np.ndarray, periodic: bool = False) -> dict[str, Any]:
    """Row means of height, mean slope and larger slope of final states (chains, L, W), with
    errors from the spread between chains (independent replicas); and the pile's mean slope
    over the bulk rows (the middle half: away from the top edge and the bottom sinks)."""
    h = np.asarray(heights, np.float64)
    mean, larger = row_slopes(h, periodic)
    hm, he = _spread(h.mean(axis=2))
    sm, se = _spread(mean)
    lm, le = _spread(larger)
    L = h.shape[1]
    bulk = slice(L // 4, L - L // 4)
    bulk_mean = _spread(mean[:, bulk].mean(axis=1)[:, None])
    bulk_larger = _spread(larger[:, bulk].mean(axis=1)[:, None])
    # sys: the bulk taken as the middle third instead of the middle half
    third = slice(L // 3, L - L // 3)
    sys_mean = abs(float(mean[:, third].mean()) - float(bulk_mean[0][0]))
    sys_larger = abs(float(larger[:, third].mean()) - float(bulk_larger[0][0]))
    pile_mean = _spread(mean.mean(axis=1)[:, None])
    pile_larger = _spread(larger.mean(axis=1)[:, None])
    top = slice(0, max(1, L // 16))
    top_larger = _spread(larger[:, top].mean(axis=1)[:, None])
    est = lambda m: Estimate(float(m[0][0]), float(m[1][0]), 0.0).to_dict()
    return {"rows": list(range(L)), "height": hm.tolist(),
            "pile_slope": est(pile_mean), "pile_larger": est(pile_larger), "top_larger": est(top_larger), "height_err": he.tolist(),
            "slope": sm.tolist(), "slope_err": se.tolist(), "larger": lm.tolist(), "larger_err": le.tolist(),
            "bulk_slope": Estimate(float(bulk_mean[0][0]), float(bulk_mean[1][0]), sys_mean).to_dict(),
            "bulk_larger": Estimate(float(bulk_larger[0][0]), float(bulk_larger[1][0]), sys_larger).to_dict(),
            "chains": int(h.shape[0])}


def tau_eff_minimum(effective: Mapping[str, Any] | None, xmin: float = 5.0) -> dict[str, Any] | None:
    """The smallest local slope tau_eff(x) for x >= xmin (above the small-avalanche regime) and
    where it lies: with a plateau this is the plateau; without one, the steepest-flattest point,
    whose drift with L says whether an L-independent exponent is being approached."""
    if not effective:
        return None
    x = np.asarray(effective["x"], float)
    t = np.asarray([np.nan if v is None else v for v in effective["tau"]], float)
    st = np.asarray([np.nan if v is None else v for v in effective["stat"]], float)
    ok = (x >= xmin) & np.isfinite(t)
    if not ok.any():
        return None
    i = np.flatnonzero(ok)[np.argmin(t[ok])]
    return {"x": float(x[i]), "tau": float(t[i]), "stat": float(st[i])}


def late_part(pool: Any, discard: float = DISCARD) -> Any:
    """The pool with the first `discard` share of every chain's records dropped (the final
    states, which end the records, are unchanged)."""
    from taichi_slides.analysis import Pool
    if not 0 <= discard < 1:
        raise ValueError(f"discard must be in [0, 1), got {discard}")
    chains = tuple({k: np.asarray(v)[int(len(v) * discard):] for k, v in c.items()} for c in pool.chains)
    return Pool(pool.model, chains, pool.heights, pool.sources, pool.fields)


def _config_runs(files: Mapping[tuple, str], p: float, s2: int) -> dict[int, str]:
    return {L: f for (pp, ss, L), f in sorted(files.items()) if pp == p and ss == s2}


def analyse_config(paths: Mapping[int, str], discard: float = DISCARD) -> dict[str, Any]:
    """Everything measured for one (p, sigma_2): per L and across L (the first `discard` share
    of every chain's record dropped as further transient, `late_part`)."""
    from taichi_slides.analysis import analyze_pool, fss_pools, group_runs, log_binned_density
    from taichi_slides.analysis.scaling import moment_analysis
    from taichi_slides.recorder import read_run
    runs = [read_run(paths[L]) for L in sorted(paths)]
    pools = {L: late_part(p, discard) for L, p in group_runs(runs).items()}
    per_L: dict[int, Any] = {}
    for L, pool in pools.items():
        a = analyze_pool(pool, observables=OBSERVABLES + ("outflow",))
        d = a.to_dict()
        dens = {}
        for k in OBSERVABLES:
            x, P = log_binned_density(np.concatenate(pool.values(k)))
            dens[k] = {"x": x.tolist(), "P": P.tolist()}
        d["density"] = dens
        d["tau_eff_min"] = {k: tau_eff_minimum((d["exponents"].get(k) or {}).get("effective"))
                            for k in OBSERVABLES}
        d["steady"] = steady_state(pool.current(), pool.heights)
        d["q4_error"] = {k: moment_error(pool.values(k)) for k in OBSERVABLES}  # relative, of <X^4>
        d["profile"] = profile(pool.heights)
        d["grains"] = pool.grains
        d["chains"] = len(pool.chains)
        per_L[L] = d
    out: dict[str, Any] = {"per_L": per_L, "moments": {}, "fss": {}, "notes": []}
    for k in OBSERVABLES:
        try:
            out["moments"][k] = moment_analysis({L: p.values(k) for L, p in pools.items()}).to_dict()
        except AnalysisError as exc:
            out["notes"].append(f"moments of {k}: {exc}")
    try:
        out["fss"] = {k: v.to_dict() for k, v in fss_pools(pools, observables=OBSERVABLES).items()}
    except AnalysisError as exc:
        out["notes"].append(f"local-in-L analysis: {exc}")
    return out


def analyse(files: Mapping[tuple, str], configs: Sequence[tuple[float, int]], progress=None) -> dict[str, Any]:
    """{"configs": {(p, sigma_2): analyse_config(...)}} for every configuration of the plan."""
    out = {}
    for p, s2 in configs:
        if progress is not None:
            progress.note(f"analysing p = {p}, sigma_2 = {s2}")
        out[(p, s2)] = analyse_config(_config_runs(files, p, s2))
        if progress is not None:
            progress.step(f"analysed p = {p}, sigma_2 = {s2}")
    return {"configs": out}


def costs(files: Mapping[tuple, str]) -> list[dict[str, Any]]:
    """Per run: grains (transient and recorded, all replicas), wall seconds, seconds per grain."""
    from taichi_slides.recorder import read_run
    rows = []
    for (p, s2, L), f in sorted(files.items(), key=lambda kv: (kv[0][2], kv[0][1], kv[0][0])):
        r = read_run(f, records=False)
        s = r.summary
        R = int(s.get("replicas", 1))
        grains = R * (int(s.get("grains_per_replica", 0)) + int(s.get("transient_grains", 0)))
        wall = float(s.get("wall_seconds", np.nan))
        rows.append({"p": p, "sigma_2": s2, "L": L, "replicas": R, "grains": grains, "wall_seconds": wall,
                     "us_per_grain": 1e6 * wall / grains if grains else np.nan,
                     "mean_mass": float(s.get("mean_mass", np.nan))})
    return rows


def to_json(data: Mapping[str, Any]) -> dict[str, Any]:
    """data with string keys (JSON has no tuple keys) and floats to 6 significant digits."""
    def conv(x):
        if isinstance(x, Mapping):
            return {(f"p={k[0]},sigma_2={k[1]}" if isinstance(k, tuple) else str(k)): conv(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [conv(v) for v in x]
        if isinstance(x, np.generic):
            return conv(x.item())
        if isinstance(x, float):   # 6 significant digits: far below every error, a smaller file
            return float(f"{x:.6g}") if np.isfinite(x) else None
        return x
    return conv(data)


DRIFT_TOL = 0.02   # the flattest tau_eff(size) counts as settled when it moves less than this per doubling of L
CRITICAL_RULE = ("critical when, for the size, the moment analysis gives D more than 3 total errors above 0 "
                 "(the cutoff grows as a power of L), tau_eff(size) has a plateau at the largest L "
                 "(`fit_exponent`'s plateau flag) and the flattest tau_eff(size) moved by less than "
                 f"{DRIFT_TOL} between the two largest L; 'cutoff grows, no L-independent exponent' when D "
                 "is more than 3 errors above 0 but either of the other two fails; not critical when D is "
                 "within 3 errors of 0")


def critical_verdict(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The verdict of CRITICAL_RULE for one configuration's analysis (`analyse_config`)."""
    m = cfg["moments"].get("size")
    Ls = sorted(cfg["per_L"])
    L = Ls[-1]
    fit = cfg["per_L"][L]["exponents"].get("size") or {}
    if not m or m["D"]["value"] is None:
        return {"verdict": "undecided", "reason": "no moment analysis of the size"}
    D, err = m["D"]["value"], m["D"]["error"]
    plateau = bool(fit.get("plateau"))
    mins = [(cfg["per_L"][x].get("tau_eff_min") or {}).get("size") for x in Ls[-2:]]
    drift = mins[1]["tau"] - mins[0]["tau"] if len(Ls) > 1 and all(mins) else None
    settled = drift is not None and abs(drift) < DRIFT_TOL
    if abs(D) <= 3 * err:
        v = "not critical"
    elif D > 3 * err and plateau and settled:
        v = "critical"
    elif D > 3 * err:
        v = "cutoff grows, no L-independent exponent"
    else:
        v = "undecided"
    drift_text = "-" if drift is None else f"{drift:+.3f} from L = {Ls[-2]} to {L}"
    return {"verdict": v, "D": m["D"], "plateau": plateau, "L": int(L), "drift": drift,
            "reason": f"D(size) = {D:.3f} ± {err:.3f} (total); tau_eff(size) plateau at L = {L}: "
                      f"{'yes' if plateau else 'no'}; flattest tau_eff(size): {drift_text}"}


def consistency(values: Mapping[Any, Mapping[str, Any]], ref: Any, sigmas: float = 2.0) -> dict[str, Any]:
    """Is each value of {key: Estimate dict} equal to values[ref] within `sigmas` combined total errors?"""
    r = values[ref]
    out = {}
    for k, v in values.items():
        if k == ref or v is None or v.get("value") is None:
            continue
        z = abs(v["value"] - r["value"]) / max(np.hypot(v["error"] or 0, r["error"] or 0), 1e-12)
        out[k] = {"z": float(z), "same": bool(z <= sigmas)}
    return {"all_same": all(x["same"] for x in out.values()), "each": out,
            "test": f"|X - X(ref)| <= {sigmas:g} sqrt(err^2 + err_ref^2), total errors"}
