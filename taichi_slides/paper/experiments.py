"""The numbers behind the figures and the results table of the reproduction.

Reads the plan's run files (recorder.reader.read_run) and the variant caches, and
hands every array to `taichi_slides.analysis`: this module fits nothing itself.
What it adds is bookkeeping (which run feeds which row), arithmetic on the
analysis' estimates (differences, interpolation on the mu0 grid), and the
statistics behind each number (L, grains, replicas, wall time).

`analyse` returns one dict: per part the data its figure draws, plus "rows"
(the main table), "study" (the disagreement study) and "conv" (error against
run time).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import platform
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from taichi_slides import analysis as A
from taichi_slides.paper import numbers as paper
from taichi_slides.recorder.reader import read_run

TAU_OBS = ("duration", "size", "mass")
SYMBOL = {"duration": "tau_t", "size": "tau_s", "mass": "tau_n", "length": "tau_l", "grains_moved": "tau_n'"}


# --- small helpers ---------------------------------------------------------------

def est(value, stat=0.0, sys=0.0) -> dict:
    """A value with its two errors, as the tables store it."""
    v = None if value is None or not np.isfinite(value) else float(value)
    return {"value": v, "stat": float(stat) if np.isfinite(stat) else None,
            "sys": float(sys) if np.isfinite(sys) else None}


def from_fit(f) -> dict:
    if f is None:
        return est(np.nan, np.nan, np.nan)
    if hasattr(f, "tau"):
        return est(f.tau, f.stat, f.sys)
    e = f.estimate if hasattr(f, "estimate") else f
    return est(e.value, e.stat, e.sys)


def err(e: dict) -> float:
    return math.hypot(e.get("stat") or 0.0, e.get("sys") or 0.0)


def diff(a: dict, b: dict) -> dict:
    """a - b, errors added in quadrature (independent runs)."""
    if a["value"] is None or b["value"] is None:
        return est(np.nan, np.nan, np.nan)
    return est(a["value"] - b["value"], math.hypot(a["stat"] or 0, b["stat"] or 0),
               math.hypot(a["sys"] or 0, b["sys"] or 0))


def machine() -> str:
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            name = next(l.split(":", 1)[1].strip() for l in fh if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import os
    return f"{name}, {os.cpu_count()} cores"


def stats_of(runs) -> dict:
    """The statistics behind a number: L, grains per replica, replicas, wall seconds."""
    runs = list(runs)
    return {"L": int(runs[0].model.L), "grains": int(sum(int(r.state["recorded"]) for r in runs)),
            "replicas": int(sum(int(r.run["replicas"]) for r in runs)),
            "grains_per_replica": int(runs[0].state["recorded"]),
            "wall_seconds": float(sum(float(r.summary.get("wall_seconds", 0.0)) for r in runs))}


# --- per part ----------------------------------------------------------------------

def fig1(plan):
    out = []
    for r in plan.group("fig1"):
        d = read_run(r.file)
        k = int(np.argmax(d.maps["size"]))
        out.append({"scene": r.scene, "mu0": d.model.mu0, "L": d.model.L, "count": d.maps["count"][k],
                    "size": int(d.maps["size"][k]), "grains": int(d.state["recorded"]) * d.run["replicas"]})
    return out


def dist(plan, progress):
    """Figs. 2-3 and the mu0 grid: distributions, exponents, geometry, spanning, intervals."""
    out = {}
    for r in plan.group("dist"):
        d = read_run(r.file)
        pool = A.pool_runs([d])
        res = A.analyze_pool(pool, observables=("duration", "size", "mass", "length", "D_par", "zeta"))
        cum = {k: A.cumulative(np.concatenate(pool.values(k))) for k in TAU_OBS}
        extra = {k: A.fit_exponent(pool.values(k), name=k) for k in ("grains_moved",)}
        # duration with the final quiet step counted: the other definition of a duration
        extra["duration+1"] = A.fit_exponent([c + 1 for c in pool.values("duration")], name="duration+1")
        # t ~ l^z: how duration grows with the length (for the paper's scaling relations)
        extra["z"] = A.fit_conditional(pool.values("length"), pool.values("duration"), x_limit=pool.L - 1,
                                       name="length")
        if abs(d.model.mu0 - paper.MU0_STAR) < 1e-9:
            extra["decades"] = decade_windows(pool)
        extra["height"] = A.time_mean_height(pool.current(), d.state["heights"])
        tot = d.state["totals"]  # since the start of the run (transient included): a share, not a fit
        extra["slope_share"] = float(np.sum(tot["slope_grains"]) / max(1, np.sum(tot["grains_moved"])))
        extra["transient"] = int(d.transient.get("grains", 0))
        sizes = np.concatenate(pool.values("size", avalanches_only=False))
        out[float(d.model.mu0)] = {"analysis": res, "cum": cum, "extra": extra, "stats": stats_of([d]),
                                   "zero_fraction": float((sizes == 0).mean()), "run": d.path}
        progress.note(f"analysed mu0 = {d.model.mu0}")
        del d, pool
    return out


def decade_windows(pool) -> dict:
    """The paper fitted by eye over about one decade: tau on every window [a, 10 a] that
    the data cover (a on a factor-2 grid), per observable."""
    out = {}
    for k in TAU_OBS:
        v = pool.values(k)
        top = max(int(c.max()) for c in v if c.size)
        fits = []
        a = 1
        while 10 * a <= top:
            try:
                fits.append(A.fit_exponent(v, window=(a, 10 * a),
                                           name=k))
            except A.AnalysisError:
                pass
            a *= 2
        out[k] = fits
    return out


def mu0_star_of(plan):
    """The analysis' mu0* estimator on the runs over mu0 at L = 128."""
    from taichi_slides import analyze
    runs = [read_run(r.file) for r in plan.group("dist")]
    return analyze.mu0_star_of_runs(runs)


def fss(plan):
    runs = [read_run(r.file) for r in plan.group("fss")]
    pools = A.group_runs(runs)
    out = {"L": {}, "stats": {**stats_of(runs), "L": f"{min(pools)}-{max(pools)}"}}
    for L, pool in pools.items():
        out["L"][L] = {"cum": {k: A.cumulative(np.concatenate(pool.values(k))) for k in ("duration", "size")},
                       "J": A.log_binned_density(np.concatenate(pool.values("outflow")))}
    sizes = A.analyze_sizes(pools, observables=("duration", "size", "outflow"))
    out["moments"] = sizes["moments"]
    out["collapse"] = sizes["collapse"]
    return out


def fig6(plan):
    out = {"P": {}, "interval": {8: {}, 4: {}}, "stats": {}}
    for r in plan.group("fig6"):
        d = read_run(r.file)
        pool = A.pool_runs([d])
        J = pool.current()
        mu0, sc = float(d.model.mu0), int(d.model.sigma_c)
        out["interval"][sc][mu0] = A.mean_interval(J)
        out["stats"][(mu0, sc)] = stats_of([d])
        if sc == 8:
            out["P"][mu0] = A.log_binned_density(np.concatenate([j[j > 0] for j in J]))
    out["fit"], out["fit_critical"] = {}, {}
    for sc, pts in out["interval"].items():
        mus = np.array(sorted(pts))
        vals = np.array([pts[m].value for m in mus])
        errs = np.array([pts[m].stat for m in mus])
        out["fit"][sc] = A.fit_exponential(mus, vals, errs)        # the whole grid, as the inset
        crit = mus >= paper.MU0_STAR - 1e-9                         # the paper's critical range only
        out["fit_critical"][sc] = A.fit_exponential(mus[crit], vals[crit], errs[crit]) if crit.sum() >= 3 else None
    return out


def fig8(plan):
    out = {}
    for r in plan.group("fig8"):
        d = read_run(r.file)
        pool = A.pool_runs([d])
        J = pool.current()
        late = [j[paper_window_start():] for j in J]
        out[float(d.model.mu0)] = {"series": A.current_series(J), "late": A.current_series(late),
                                   "stats": stats_of([d])}
    return out


def paper_window_start() -> int:
    """The paper fits J(t) for t > 40 (thousands of grains)."""
    return 40 * A.CURRENT_WINDOW


def slope(plan):
    out = {}
    for r in plan.group("slope"):
        d = read_run(r.file, records=False)
        height, sl = A.state_means(d.state["heights"], d.model.boundary == "periodic")
        out[float(d.model.mu0)] = {"slope": sl, "height": height, "stats": stats_of([d]),
                                   "settled": bool(d.transient.get("settled", True))}
    return out


def convergence(plan, dist_data):
    """|estimate - exact| against wall time at mu0 = 1 (periodic), from prefixes of each run.

    The wall time of a prefix is its share of the run's recording time (a run
    records at a steady rate); the statistical error is the analysis' stat.
    """
    out = {"L": {}, "machine": machine()}
    for r in plan.group("conv"):
        d = read_run(r.file)
        pool = A.pool_runs([d])
        n = int(d.state["recorded"])
        secs = float(d.summary.get("record_seconds", d.summary.get("wall_seconds", 0.0)))
        threads = d.run.get("threads") or 1
        rows = []
        m = n
        fractions = []
        while m >= max(5000, n // 64):
            fractions.append(m)
            m //= 2
        for m in sorted(fractions):
            sub = [{k: v[:m] for k, v in c.items()} for c in pool.chains]
            part = SimpleNamespace(model=d.model, records={k: np.stack([c[k] for c in sub]) for k in pool.fields},
                                   state={"heights": d.state["heights"]}, run=d.run, path=d.path)
            p = A.pool_runs([part])
            row = {"grains": m * len(sub), "seconds": secs * m / n, "threads": threads}
            for k, exact in (("duration", 1.5), ("size", 4 / 3)):
                try:
                    f = A.fit_exponent(p.values(k), name=k)
                    row[k] = {"error": abs(f.tau - exact), "stat": f.stat, "sys": f.sys, "tau": f.tau}
                except A.AnalysisError:
                    pass
            moved = A.mean_per_grain(p.values("grains_moved", avalanches_only=False))
            row["moved"] = {"error": abs(moved.value - d.model.L), "stat": moved.stat, "value": moved.value}
            h = A.time_mean_height(pool.current(), d.state["heights"], first=m)
            row["height"] = {"error": abs(h.value - 0.5), "stat": h.stat, "value": h.value}
            rows.append(row)
        out["L"][int(d.model.L)] = rows
        del d, pool
    if 0.4 in dist_data:  # the statistical error of tau_t at mu0 = 0.4, L = 128, open
        d = read_run(dist_data[0.4]["run"])
        pool = A.pool_runs([d])
        n = int(d.state["recorded"])
        secs = float(d.summary.get("record_seconds", 0.0))
        rows = []
        m = n
        while m >= max(5000, n // 64):
            f = A.fit_exponent([c["duration"][:m][c["size"][:m] > 0] for c in pool.chains], name="duration")
            rows.append({"seconds": secs * m / n, "grains": m * len(pool.chains), "stat": f.stat, "tau": f.tau})
            m //= 2
        out["mu0_04"] = sorted(rows, key=lambda r: r["seconds"])
        out["L04"] = int(d.model.L)
    return out


# --- the disagreement study: variant readings ---------------------------------------

def _variant_pool(name, cfg, path):
    z = np.load(path)
    records = {k: z[k] for k in z.files if k not in ("heights", "wall_seconds")}
    run = SimpleNamespace(model=cfg, records=records, state={"heights": z["heights"]}, run={"seed": 1},
                          path=str(path))
    return A.pool_runs([run]), float(z["wall_seconds"])


def variants(plan, variant_runs):
    out = {}
    for name, switches, cfg, sizes, path in variant_runs:
        pool, wall = _variant_pool(name, cfg, path)
        res = A.analyze_pool(pool, observables=("duration", "size", "mass", "length"))
        out[name] = {"analysis": res, "stats": {"L": cfg.L, "grains": pool.grains, "replicas": sizes["replicas"],
                                                "grains_per_replica": sizes["grains"], "wall_seconds": wall},
                     "mean_J": A.mean_per_grain(pool.current()).value}
    for r in plan.group("rules"):
        d = read_run(r.file)
        pool = A.pool_runs([d])
        res = A.analyze_pool(pool, observables=("duration", "size", "mass", "length"))
        out[r.key["rule"]] = {"analysis": res, "stats": stats_of([d]),
                              "mean_J": A.mean_per_grain(pool.current()).value}
    return out


# --- everything --------------------------------------------------------------------

class Cache:
    """Analysis results per group, pickled in RUNS/analysis, keyed by the group's input files
    (their names carry the hash of their configuration; size and mtime catch a rerun) and by
    the source of the analysis code: a second call with nothing new only redraws."""

    def __init__(self, plan):
        self.dir = plan.runs_dir / "analysis"
        code = b"".join(_source(m) for m in (A, sys.modules[__name__], paper))
        self.code = hashlib.sha256(code).hexdigest()[:12]

    def get(self, name, files, compute):
        stamp = [(os.path.basename(str(f)), os.path.getsize(f), int(os.path.getmtime(f))) for f in files]
        key = hashlib.sha256(json.dumps([name, stamp, self.code]).encode()).hexdigest()[:12]
        path = self.dir / f"{name}_{key}.pkl"
        if path.exists():
            try:
                with open(path, "rb") as fh:
                    return pickle.load(fh)
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError):
                pass  # a damaged cache is recomputed
        value = compute()
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
        return value


def _source(module) -> bytes:
    """A module's source; a package's is all of its files' (a change in any is a change)."""
    if not hasattr(module, "__path__"):
        return Path(module.__file__).read_bytes()
    files = sorted(p for d in module.__path__ for p in Path(d).rglob("*.py"))
    return b"".join(p.read_bytes() for p in files)


def analyse(plan, variant_runs, progress) -> dict:
    parts = set(plan.parts)
    cache = Cache(plan)
    files = {g: [r.file for r in plan.group(g)] for g in ("fig1", "dist", "fss", "fig6", "fig8", "slope", "conv",
                                                          "rules")}
    data = {"mode": plan.mode, "machine": machine(), "parts": sorted(parts)}
    if "fig1" in parts:
        data["fig1"] = cache.get("fig1", files["fig1"], lambda: fig1(plan))
        progress.step("analysed fig1")
    if parts & {"fig2", "fig3", "convergence", "study"}:
        data["dist"] = cache.get("dist", files["dist"], lambda: dist(plan, progress))
        data["mu0_star"] = cache.get("mu0_star", files["dist"], lambda: mu0_star_of(plan))
        for p in ("fig2", "fig3"):
            if p in parts:
                progress.step(f"analysed {p}")
    if parts & {"fig4", "fig5", "fig7"}:
        data["fss"] = cache.get("fss", files["fss"], lambda: fss(plan))
        for p in ("fig4", "fig5", "fig7"):
            if p in parts:
                progress.step(f"analysed {p}")
    if "fig6" in parts:
        data["fig6"] = cache.get("fig6", files["fig6"], lambda: fig6(plan))
        progress.step("analysed fig6")
    if "fig8" in parts:
        data["fig8"] = cache.get("fig8", files["fig8"], lambda: fig8(plan))
        progress.step("analysed fig8")
    if "slope" in parts:
        data["slope"] = cache.get("slope", files["slope"], lambda: slope(plan))
        progress.step("analysed slope")
    if "convergence" in parts:
        data["conv"] = cache.get("conv", files["conv"] + files["dist"], lambda: convergence(plan, data["dist"]))
        progress.step("analysed convergence")
    if "study" in parts:
        data["variants"] = cache.get("variants", files["rules"] + [v[-1] for v in variant_runs],
                                     lambda: variants(plan, variant_runs))
        progress.step("analysed study")
    return data
