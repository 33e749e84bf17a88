"""The command line of the analysis: exponents with errors, geometry, outflow, state, moments.

    python -m taichi_slides.analyze RUN.h5 [RUN2.h5 ...] [--json] [--window OBS=LO:HI ...]
                                    [--small-window OBS=LO:HI ...] [--observables OBS,...] [--mu0-star]
    python -m taichi_slides.analyze --fss RUN.h5 ... [--json]

Files with the same model parameters are pooled (seeds, replicas); files that
differ only in L feed the moment analysis and the collapses (the other numbers
are those of the largest L); with --mu0-star the files are a grid over mu0; with --fss they are runs at three or more L
in ratio 2 (L, 2L, 4L, ...), at one or more mu0, and the command prints the local
exponents of successive pairs and triples of L and their extrapolation to L -> inf.
Files are read only through `recorder.reader.read_run`; all numbers come from
`taichi_slides.analysis`.  Bad input: one line on stderr, exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

import numpy as np

from . import analysis as A
from .config import ConfigError
from .recorder.reader import read_run

WINDOW_NAMES = A.OBSERVABLES + tuple(A.GEOMETRY)


class _Refusal(Exception):
    pass


def _parse_windows(items: Sequence[str] | None, flag: str) -> dict[str, tuple[int, int]]:
    out = {}
    for item in items or ():
        name, sep, rng = item.partition("=")
        lo, sep2, hi = rng.partition(":")
        if not sep or not sep2 or name not in WINDOW_NAMES:
            raise _Refusal(f"{flag} must be OBS=LO:HI with OBS one of {', '.join(WINDOW_NAMES)}, got {item!r}")
        try:
            a, b = int(lo), int(hi)
        except ValueError:
            raise _Refusal(f"{flag} {name}: LO and HI must be integers with 1 <= LO < HI, got {rng!r}") from None
        if not 1 <= a < b:
            raise _Refusal(f"{flag} {name}: need integers 1 <= LO < HI, got {rng!r}")
        out[name] = (a, b)
    return out


def _read(paths: Sequence[str]):
    runs = []
    for p in paths:
        d = read_run(p)
        recorded = int(d.state.get("recorded", 0))
        sizes = [np.asarray(v).shape[-1] for v in d.records.values()]
        if recorded == 0 or (sizes and min(sizes) == 0):
            raise _Refusal(f"{p} has no recorded grains (a run with --grains 0, or one cut in its transient)")
        runs.append(d)
    return runs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m taichi_slides.analyze", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="RUN.h5")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--window", action="append", metavar="OBS=LO:HI",
                   help=f"large-avalanche fit window of OBS ({', '.join(WINDOW_NAMES)}), inclusive")
    p.add_argument("--small-window", action="append", metavar="OBS=LO:HI",
                   help="small-avalanche fit window of a distribution")
    p.add_argument("--observables", metavar="OBS,...",
                   help="analyse only these (each must have been recorded)")
    p.add_argument("--mu0-star", action="store_true",
                   help="the files are runs over mu0 (all else equal): estimate mu0*")
    p.add_argument("--fss", action="store_true",
                   help="finite-size scaling: files at 3+ L in ratio 2 (one or more mu0, all else equal)")
    return p


def _fss(runs, observables=None) -> dict[str, Any]:
    """{"exponents": {str(mu0): {OBS: ...}}}: `analysis.fss_pools` per mu0 (docs/analysis.md)."""
    by_mu: dict[float, list] = {}
    ref = runs[0].model.to_dict()
    for r in runs:
        m = r.model.to_dict()
        diff = [k for k in sorted(m) if k not in ("mu0", "L", "W") and m[k] != ref[k]]
        if diff:
            raise _Refusal(f"{r.path} and {runs[0].path} differ in {diff[0]} ({m[diff[0]]!r} and "
                           f"{ref[diff[0]]!r}); --fss needs runs that differ only in L and mu0")
        by_mu.setdefault(float(m["mu0"]), []).append(r)
    out = {}
    for mu, rs in sorted(by_mu.items(), reverse=True):
        pools = A.group_runs(rs)
        try:
            A.check_sizes(pools)
        except A.AnalysisError as exc:
            raise _Refusal(f"--fss at mu0 = {mu}: {exc}") from None
        res = A.fss_pools(pools, observables or A.FSS_OBSERVABLES)
        out[str(mu)] = {k: v.to_dict() for k, v in res.items()}
    return {"exponents": out}


def _fss_table(result: dict[str, Any]) -> str:
    lines = []
    for mu, obs in result["exponents"].items():
        for k, r in obs.items():
            lines.append(f"mu0 = {mu}, {k}, L = {r['L']}: {r['verdict']} ({r['reason']})")
            lines.append(f"  {'L':<16} {'D':>24} {'tau':>24} {'curvature':>24}")
            for loc in r["local"]:
                lines.append(f"  {str(loc['L']):<16} " + " ".join(f"{_fmt(loc[x]):>24}"
                                                                  for x in ("D", "tau", "curvature")))
            lines.append(f"  {'L -> inf':<16} " + " ".join(f"{_fmt(r[x]):>24}" for x in ("D", "tau", "curvature"))
                         + f"   [{r['extrapolation']['D']['how']}]")
            cut = r.get("cutoff")
            if cut is not None:
                lines.append(f"  cross-check: D from the quantile P(X >= x_p) = {cut['p']:g}: {_fmt(cut['D'])}")
            c = r.get("collapse")
            if c is not None:
                lines.append(f"  collapse: multifractal {_n(c['multifractal']['measure'], '.3g')}, FSS "
                             f"{_n(c['fss']['measure'], '.3g')} (D = {_n(c['fss']['D'], '.3f')})")
    lines.append("errors: value +- stat (block bootstrap) +- sys (q range, pairs against triples; for L -> inf also "
                 "the omega bracket; docs/analysis.md, Finite-size scaling)")
    return "\n".join(lines)


def _mu0_star(runs) -> dict[str, Any]:
    by_mu: dict[float, list] = {}
    ref = runs[0].model.to_dict()
    for r in runs:
        m = r.model.to_dict()
        diff = [k for k in sorted(m) if k != "mu0" and m[k] != ref[k]]
        if diff:
            raise _Refusal(f"{r.path} and {runs[0].path} differ in {diff[0]} ({m[diff[0]]!r} and "
                           f"{ref[diff[0]]!r}); --mu0-star needs runs that differ only in mu0")
        by_mu.setdefault(float(m["mu0"]), []).append(r)
    rows = []
    for mu, rs in sorted(by_mu.items(), reverse=True):
        pool = A.pool_runs(rs)
        plateau = spanning = interval = None
        if pool.has("size"):
            fit = A.fit_exponent(pool.values("size"), name="size")
            lo, hi = fit.xmin, fit.xmax
            e = fit.effective
            inside = (e.lo >= lo / A.FAMILY_FACTORS[-1] - 1) & (e.hi <= hi * A.FAMILY_FACTORS[-1] + 2)
            plateau = float(np.median(e.value[inside])) if inside.any() else fit.tau
        if pool.has("length"):
            lengths = np.concatenate(pool.values("length"))
            spanning = float((lengths >= pool.L).mean())
        if pool.has("outflow"):
            interval = A.mean_interval(pool.current()).value
        rows.append({"mu0": mu, "plateau": plateau, "spanning": spanning, "interval": interval})
    cols = {k: (None if any(r[k] is None for r in rows) else [r[k] for r in rows])
            for k in ("plateau", "spanning", "interval")}
    return {"mu0_star": A.mu0_star([r["mu0"] for r in rows], **cols), "grid": rows}


def mu0_star_of_runs(runs) -> dict[str, Any]:
    """What `--mu0-star` computes, for scripts: runs (as `recorder.reader.read_run` returns them) over
    mu0, all else equal -> {"mu0_star": {signature: {value, error, criterion}}, "grid": [...]}."""
    try:
        return _mu0_star(runs)
    except _Refusal as exc:
        raise A.AnalysisError(str(exc)) from None


def _n(x, spec: str) -> str:
    """A number of the table, "-" where the analysis has none."""
    return "-" if x is None else format(x, spec)


def _fmt(e: dict | None, key="value") -> str:
    if e is None or e.get(key) is None:
        return "-"
    return f"{e[key]:.4g} +- {_n(e['stat'], '.2g')} +- {_n(e['sys'], '.2g')}"


def _table(result: dict[str, Any]) -> str:
    lines = [f"L = {result['L']}"]
    lines.append(f"{'observable':<10} {'tau':>8} {'stat':>7} {'sys':>7}  {'window':<16} {'n':>8}  "
                 f"{'crossover':>9}  small: tau +- stat +- sys [window]")
    for k, e in result["exponents"].items():
        if e is None:
            lines.append(f"{k:<10} -")
            continue
        small = e["small"]
        sm = (f"{_n(small['tau'], '.3f')} +- {_n(small['stat'], '.3f')} +- {_n(small['sys'], '.3f')} "
              f"[{small['xmin']}, {small['xmax']}]" if small else "-")
        cross = _n(e["crossover"], ".1f")
        flat = "" if e["plateau"] else "  (tau_eff has no plateau: not a power law)"
        lines.append(f"{k:<10} {_n(e['tau'], '8.3f'):>8} {_n(e['stat'], '7.3f'):>7} {_n(e['sys'], '7.3f'):>7}  "
                     f"{'[%d, %d]' % (e['xmin'], e['xmax']):<16} {e['n']:8d}  {cross:>9}  {sm}{flat}")
    for k in A.GEOMETRY:
        g = result.get(k)
        lines.append(f"{k:<10} " + ("-" if g is None else
                                    f"{_n(g['value'], '8.3f'):>8} {_n(g['stat'], '7.3f'):>7} "
                                    f"{_n(g['sys'], '7.3f'):>7}  [{g['xmin']}, {g['xmax']}] (length)"))
    o = result["outflow"]
    lines.append(f"mean interval between outflow events: {_fmt(o['mean_interval'])} grains")
    lines.append(f"mean current J: {_fmt(o['mean_current'])}, slope of J(t): {_fmt(o['current_slope'])} per grain")
    s = result["state"]
    lines.append(f"final state: mean height {_fmt(s['mean_height'])}, mean slope {_fmt(s['mean_slope'])}")
    if result.get("spanning_fraction") is not None:
        lines.append(f"avalanches reaching the bottom row: {result['spanning_fraction']:.4g}")
    for k, m in result.get("moments", {}).items():
        lines.append(f"moments of {k} over L = {m['L']}: D = {_fmt(m['D'])}, tau = {_fmt(m['tau'])}, "
                     f"curvature {_n(m['curvature']['value'], '.3g')} +- {_n(m['curvature']['stat'], '.2g')} "
                     f"({'linear' if m['linear'] else 'not linear'})")
    for k, c in result.get("collapse", {}).items():
        lines.append(f"collapse of {k}: multifractal {_n(c['multifractal']['measure'], '.3g')}, "
                     f"FSS {_n(c['fss']['measure'], '.3g')} (beta = {_n(c['fss']['beta'], '.3f')}, "
                     f"D = {_n(c['fss']['D'], '.3f')})")
    for n in result.get("notes", []):
        lines.append(f"note: {n}")
    lines.append("errors: stat = block bootstrap over consecutive grains; sys = largest deviation over nearby "
                 "windows and two estimators, less its noise (docs/analysis.md)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        windows = _parse_windows(args.window, "--window")
        small = _parse_windows(args.small_window, "--small-window")
        observables = [o.strip() for o in args.observables.split(",") if o.strip()] if args.observables else None
        for o in observables or ():
            if o not in WINDOW_NAMES:
                raise _Refusal(f"--observables: unknown observable {o!r}; known: {', '.join(WINDOW_NAMES)}")
        runs = _read(args.files)
        if args.fss and args.mu0_star:
            raise _Refusal("--fss and --mu0-star are different analyses; give one")
        if args.fss:
            if windows or small:
                raise _Refusal("--fss takes no --window or --small-window (moments need no window)")
            result = _fss(runs, observables)
            return _emit(json.dumps(result) if args.json else _fss_table(result))
        if args.mu0_star:
            result = _mu0_star(runs)
            if args.json:
                return _emit(json.dumps(result))
            lines = []
            for k, v in result["mu0_star"].items():
                val = "not on the grid" if v["value"] is None else f"{v['value']:.3f} +- {v['error']:.3f}"
                lines.append(f"mu0* ({k}): {val}  [{v['criterion']}]")
            return _emit("\n".join(lines))
        pools = A.group_runs(runs)
        top = max(pools)
        result = A.analyze_pool(pools[top], windows, small, observables).to_dict()
        if len(pools) > 1:
            sizes = A.analyze_sizes(pools)
            result["moments"] = {k: m.to_dict() for k, m in sizes["moments"].items()}
            result["collapse"] = {k: c.to_dict() for k, c in sizes["collapse"].items()}
    except (_Refusal, A.AnalysisError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return _emit(json.dumps(result) if args.json else _table(result))


def _emit(text: str) -> int:
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into `head`: the reader has what it wanted
        sys.stdout = None
    return 0


if __name__ == "__main__":
    sys.exit(main())
