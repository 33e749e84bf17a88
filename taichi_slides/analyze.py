"""The command line of the analysis: exponents with errors, geometry, outflow, state, moments.

    python -m taichi_slides.analyze RUN.h5 [RUN2.h5 ...] [--json] [--window OBS=LO:HI ...]
                                    [--small-window OBS=LO:HI ...] [--observables OBS,...] [--mu0-star]
    python -m taichi_slides.analyze --fss RUN.h5 ... [--json]
    python -m taichi_slides.analyze RUN.h5 --watch SECONDS [...]

Files with the same model parameters are pooled (seeds, replicas); files that
differ only in L feed the moment analysis and the collapses (the other numbers
are those of the largest L); with --mu0-star the files are a grid over mu0; with --fss they are runs at three or more L
in ratio 2 (L, 2L, 4L, ...), at one or more mu0, and the command prints the local
exponents of successive pairs and triples of L and their extrapolation to L -> inf.
Files are read only through `recorder.reader` (`read_run` for the state, `iter_records`
streaming the records in chunks into `analysis.PoolTallies`: memory stays bounded
whatever the file's length, and the numbers are those of the records in memory to the
last bit).  While a run writes RUN.h5, its last checkpoint is read (`recorder.live`),
and one line on stderr says so.  All numbers come from `taichi_slides.analysis`.  Bad
input: one line on stderr, exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any, Sequence

import numpy as np

from . import analysis as A
from .config import ConfigError
from .recorder.errors import RunFileError
from .recorder.live import RETRY_SECONDS, TRIES, live_partial, read_newest
from .recorder.reader import CHUNK_VALUES, iter_records, read_run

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


def _read(paths: Sequence[str], records: bool = False):
    """The runs, their records loaded only with `records` (the in-memory path: `analyze`
    itself streams them, `_stream`)."""
    runs = []
    for p in paths:
        d = read_run(p, records=records)
        recorded = int(d.state.get("recorded", 0))
        sizes = [np.asarray(v).shape[-1] for v in d.records.values()]
        if recorded == 0 or (sizes and min(sizes) == 0):
            raise _Refusal(f"{p} has no recorded grains (a run with --grains 0, or one cut in its transient)")
        runs.append(d)
    return runs


def _stream(runs, chunk_values: int = CHUNK_VALUES):
    """A pool of runs as `analysis.PoolTallies`, the records read in chunks of about
    `chunk_values` values per field, twice (peak memory: a few chunks, whatever the length)."""
    fields = A.pool_fields(runs)
    use = [f for f in fields if f in A.ANALYSED_FIELDS]
    first, records = [], []
    for r in runs:
        first.append(len(records))
        records += [int(r.state["recorded"])] * int(r.state["heights"].shape[0])
    heights = np.concatenate([r.state["heights"] for r in runs])
    sources = tuple(r.path for r in runs for _ in range(r.state["heights"].shape[0]))

    def chunks():
        for off, r in zip(first, runs):
            # the grains of the state read (a live run checkpoints on meanwhile)
            for k, chunk in iter_records(r.path, use, chunk_values, grains=int(r.state["recorded"]),
                                         live=getattr(r, "live", False)):
                yield off + k, chunk
    return A.tally_pool(runs[0].model, fields, records, heights, sources, chunks)


class _Pools:
    """How runs become pools: streamed tallies (the command), or records in memory; and
    which file of each run is read (the newest consistent data: `recorder.live`)."""

    def __init__(self, in_memory: bool = False, chunk_values: int = CHUNK_VALUES):
        self.in_memory, self.chunk_values = in_memory, chunk_values
        self.live, self.live_read, self.notes = True, False, []

    def read(self, paths):
        runs, self.live_read = [], False
        for p in paths:
            if not self.live:
                runs += _read([p], records=self.in_memory)
                continue
            d, note = read_newest(p, self._read_one)
            if note:
                self.notes.append(note)
                self.live_read = self.live_read or d.path != p
            runs.append(d)
        return runs

    def _read_one(self, path: str, live: bool):
        if not live:
            return _read([path], records=self.in_memory)[0]
        d = read_run(path, records=self.in_memory, live=True)
        d.live = True
        if int(d.state.get("recorded", 0)) == 0:   # nothing recorded yet: RUN.h5 may hold more
            from .recorder.journal import NoCheckpoint
            raise NoCheckpoint(f"{path} has no recorded grains yet")
        return d

    def __call__(self, runs):
        return A.pool_runs(runs) if self.in_memory else _stream(runs, self.chunk_values)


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
    p.add_argument("--watch", type=float, metavar="SECONDS",
                   help="reprint the table every SECONDS while a run writes the files, until they are complete")
    p.add_argument("--fss", action="store_true",
                   help="finite-size scaling: files at 3+ L in ratio 2 (one or more mu0, all else equal)")
    return p


def _fss(runs, observables=None, make=None) -> dict[str, Any]:
    """{"exponents": {str(mu0): {OBS: ...}}}: `analysis.fss_pools` per mu0 (docs/analysis.md)."""
    by_mu: dict[float, list] = {}
    ref = runs[0].model.to_dict()
    var = "mu0" if runs[0].model.model == "tadic" else "p"  # the parameter a family may vary: scsm's p
    for r in runs:
        m = r.model.to_dict()
        diff = [k for k in sorted(set(m) | set(ref)) if k not in (var, "L", "W") and m.get(k) != ref.get(k)]
        if diff:
            raise _Refusal(f"{r.path} and {runs[0].path} differ in {diff[0]} ({m.get(diff[0])!r} and "
                           f"{ref.get(diff[0])!r}); --fss needs runs that differ only in L and {var}")
        by_mu.setdefault(float(m[var]), []).append(r)
    out = {}
    for mu, rs in sorted(by_mu.items(), reverse=True):
        try:
            pools = A.group_runs(rs, make)
            A.check_sizes(pools)
        except A.AnalysisError as exc:
            raise _Refusal(f"--fss at {var} = {mu}: {exc}") from None
        res = A.fss_pools(pools, observables or A.FSS_OBSERVABLES)
        out[str(mu)] = {k: v.to_dict() for k, v in res.items()}
    return {"exponents": out, "parameter": var}


def _fss_table(result: dict[str, Any]) -> str:
    lines = []
    for mu, obs in result["exponents"].items():
        for k, r in obs.items():
            lines.append(f"{result.get('parameter', 'mu0')} = {mu}, {k}, L = {r['L']}: {r['verdict']} ({r['reason']})")
            cols = ("D", "tau", "tau_at_D", "curvature")   # tau_at_D: what tau_inf extrapolates
            lines.append(f"  {'L':<16} " + " ".join(f"{'tau at D_inf' if x == 'tau_at_D' else x:>24}" for x in cols))
            for loc in r["local"]:
                lines.append(f"  {str(loc['L']):<16} " + " ".join(
                    f"{_fmt(loc[x]) if x in loc else '-':>24}" for x in cols))
            lines.append(f"  {'L -> inf':<16} " + " ".join(
                f"{_fmt(r['tau' if x == 'tau_at_D' else x]) if x != 'tau' else '':>24}" for x in cols)
                + f"   [{r['extrapolation']['D']['how']}]")
            scaled = r.get("cutoff_scaled")
            if scaled is not None:
                lines.append(f"  cross-check: D from the scaled quantile P(X >= x_p) = {scaled['p0']:g} "
                             f"(L/L_min)^-{scaled['kappa']:.3f}: {_fmt(scaled['D'])}")
            cut = r.get("cutoff")
            if cut is not None:   # listed, never a confirmation: at fixed p the quantile slides along the cutoff
                lines.append(f"  (fixed-p quantile P(X >= x_p) = {cut['p']:g}, biased low: {_fmt(cut['D'])})")
            c = r.get("collapse")
            if c is not None:
                lines.append(f"  collapse: multifractal {_n(c['multifractal']['measure'], '.3g')}, FSS "
                             f"{_n(c['fss']['measure'], '.3g')} (D = {_n(c['fss']['D'], '.3f')})")
    lines.append("tau: each subset's own fit; tau at D_inf: its line read at the extrapolated D, which tau_inf "
                 "extrapolates (each subset's own tau is a sys source)")
    lines.append("errors: value +- stat (block bootstrap) +- sys (q range, pairs against triples; for L -> inf also "
                 "the omega bracket; docs/analysis.md, Finite-size scaling)")
    return "\n".join(lines)


def _mu0_star(runs, make=None) -> dict[str, Any]:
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
        pool = (make or A.pool_runs)(rs)
        plateau = spanning = interval = None
        if pool.has("size"):
            fit = A.fit_exponent(pool.tally("size"), name="size")
            lo, hi = fit.xmin, fit.xmax
            e = fit.effective
            inside = (e.lo >= lo / A.FAMILY_FACTORS[-1] - 1) & (e.hi <= hi * A.FAMILY_FACTORS[-1] + 2)
            plateau = float(np.median(e.value[inside])) if inside.any() else fit.tau
        if pool.has("length"):
            spanning = A.spanning_fraction(pool.tally("length"), pool.L)
        if pool.has("outflow"):
            interval = A.mean_interval(pool.intervals()).value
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


def _text(args, make: "_Pools", windows, small, observables) -> str:
    """What the command prints for `args` (raises _Refusal, AnalysisError, ConfigError)."""
    runs = make.read(args.files)
    if args.fss and args.mu0_star:
        raise _Refusal("--fss and --mu0-star are different analyses; give one")
    if args.fss:
        if windows or small:
            raise _Refusal("--fss takes no --window or --small-window (moments need no window)")
        result = _fss(runs, observables, make)
        return json.dumps(result) if args.json else _fss_table(result)
    if args.mu0_star:
        result = _mu0_star(runs, make)
        if args.json:
            return json.dumps(result)
        lines = []
        for k, v in result["mu0_star"].items():
            val = "not on the grid" if v["value"] is None else f"{v['value']:.3f} +- {v['error']:.3f}"
            lines.append(f"mu0* ({k}): {val}  [{v['criterion']}]")
        return "\n".join(lines)
    pools = A.group_runs(runs, make)
    top = max(pools)
    result = A.analyze_pool(pools[top], windows, small, observables).to_dict()
    if len(pools) > 1:
        sizes = A.analyze_sizes(pools)
        result["moments"] = {k: m.to_dict() for k, m in sizes["moments"].items()}
        result["collapse"] = {k: c.to_dict() for k, c in sizes["collapse"].items()}
    return json.dumps(result) if args.json else _table(result)


def _live_text(args, make: "_Pools", *rest) -> str:
    """`_text` of the newest consistent data; a live partial that tears while its records
    stream is read again (recorder.live.TRIES times), then RUN.h5 is read instead."""
    for k in range(TRIES):
        make.notes = []
        try:
            text = _text(args, make, *rest)
            break
        except RunFileError:
            if not make.live_read:   # nothing live was read: the error is the file's own
                raise
            time.sleep(RETRY_SECONDS * (k + 1))
    else:
        make.notes, make.live = [], False
        text = _text(args, make, *rest)
        make.live = True
        make.notes = [f"{p}: a run is writing it; its partial did not read consistently; read {p}"
                      for p in args.files if live_partial(p)]
    for n in make.notes:
        print(n, file=sys.stderr)
    return text


def _complete(paths: Sequence[str]) -> bool:
    """Every file is in place, complete, and no run is writing it."""
    for p in paths:
        if live_partial(p) or not os.path.exists(p):
            return False
        try:
            if read_run(p, records=False).status != "complete":
                return False
        except RunFileError:
            return False
    return True


def _watch(args, make: "_Pools", *rest) -> int:
    """Reprint the table every --watch seconds until every file is complete, then exit 0."""
    waiting = False
    while True:
        missing = [p for p in args.files if not os.path.exists(p) and not live_partial(p)]
        done = not missing and _complete(args.files)
        if missing:
            if not waiting:
                print(f"waiting for {', '.join(missing)}: no run file yet", file=sys.stderr)
                waiting = True
        else:
            waiting = False
            try:
                text = _live_text(args, make, *rest)
                stamp = time.strftime("%H:%M:%S")
                if _emit(text if args.json else f"--- {stamp}\n{text}") or sys.stdout is None:
                    return 0
            except (_Refusal, A.AnalysisError, ConfigError) as exc:
                if done:
                    print(f"error: {exc}", file=sys.stderr)
                    return 2
                print(f"waiting: {exc}", file=sys.stderr)   # e.g. nothing recorded yet
        if done:
            return 0
        time.sleep(args.watch)


def main(argv: Sequence[str] | None = None, pools: _Pools | None = None) -> int:
    """The command; `pools` (tests) picks how runs become pools (default: streamed)."""
    args = build_parser().parse_args(argv)
    make = pools or _Pools()
    try:
        windows = _parse_windows(args.window, "--window")
        small = _parse_windows(args.small_window, "--small-window")
        observables = [o.strip() for o in args.observables.split(",") if o.strip()] if args.observables else None
        for o in observables or ():
            if o not in WINDOW_NAMES:
                raise _Refusal(f"--observables: unknown observable {o!r}; known: {', '.join(WINDOW_NAMES)}")
        if args.watch is not None:
            if not (math.isfinite(args.watch) and args.watch > 0):
                raise _Refusal(f"--watch must be a number of seconds > 0, got {args.watch:g}")
            return _watch(args, make, windows, small, observables)
        text = _live_text(args, make, windows, small, observables)
    except (_Refusal, A.AnalysisError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return _emit(text)


def _emit(text: str) -> int:
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into `head`: the reader has what it wanted
        sys.stdout = None
    return 0


if __name__ == "__main__":
    sys.exit(main())
