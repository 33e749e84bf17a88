"""The disagreement study under the results table: what each disagreement with the paper
was checked against (other definitions of the observables, one-decade windows, the mu0
at which ours equals the paper's value, the scaling relations, other readings of the
rules), as rows of its own and as one-line accounts for the main table's rows.
"""
from __future__ import annotations

import math

import numpy as np

from taichi_slides.paper import numbers as paper
from taichi_slides.paper.experiments import SYMBOL, TAU_OBS, err, est, from_fit


def tau_at(dist, mu0, obs, small=False):
    """Our exponent of `obs` (its small-avalanche one if `small`) at mu0, as an estimate."""
    f = dist[mu0]["analysis"].exponents.get(obs)
    if f is None:
        return est(np.nan, np.nan, np.nan)
    f = f.small if small else f
    return from_fit(f) if f is not None else est(np.nan, np.nan, np.nan)


class Study:
    """The study's rows and, per paper number, the one-line account of what was checked."""

    def __init__(self, data):
        self.data = data
        self.rows = []
        self.notes = {}
        if "dist" in data:
            self._definitions()
            self._windows()
            self._shift()
            self._consistency()
        if "variants" in data:
            self._rules()

    def add(self, sid, question, reading, values, conclusion):
        self.rows.append({"id": sid, "question": question, "reading": reading, "values": values,
                          "conclusion": conclusion})

    def explain(self, obs, small) -> str:
        return self.notes.get((obs, small), "")

    def _note(self, obs, small, text):
        self.notes[(obs, small)] = (self.notes.get((obs, small), "") + " " + text).strip()

    def _fmt(self, e):
        return "-" if e.get("value") is None else f"{e['value']:.3f} ± {e['stat']:.3f} ± {e['sys']:.3f}"

    def _definitions(self):
        dist = self.data["dist"]
        d = dist[paper.MU0_STAR]
        base = d["analysis"].exponents
        plus = d["extra"]["duration+1"]
        self.add("def:duration+1", "Duration counted with the final quiet step?", "t + 1 instead of t, mu0 = 0.4",
                 {"tau_t": [self._fmt(from_fit(base["duration"])), self._fmt(from_fit(plus))],
                  "tau_t^s": [self._fmt(from_fit(base["duration"].small)) if base["duration"].small else "-",
                              self._fmt(from_fit(plus.small)) if plus.small else "-"]},
                 _shift_text(from_fit(base["duration"]), from_fit(plus), "large tau_t") + "; " +
                 (_shift_text(from_fit(base["duration"].small), from_fit(plus.small), "small tau_t^s")
                  if base["duration"].small is not None and plus.small is not None else "no small window"))
        self._note("duration", True, f"t+1: tau_t^s {self._fmt(from_fit(plus.small)) if plus.small else '-'}.")
        self._note("duration", False, f"t+1: {self._fmt(from_fit(plus))}.")
        p0 = d["zero_fraction"]
        share = d["extra"]["slope_share"]
        self.add("rule:ii-share", "How much does rule (ii) move at mu0 = 0.4?",
                 "grains moved by rule (ii) / all grains moved (run totals)",
                 {"share": f"{share:.2e}", "transient grains (auto)": str(d["extra"]["transient"])},
                 "rule (ii) moves a negligible share: no reading of rule (ii) (order, one grain per step, "
                 "ties) can move the mu0 = 0.4 exponents" if share < 1e-3 else
                 "rule (ii) carries a visible share: its reading matters")
        self.add("def:zeros", "Zero-size events in the normalisation?", "P over all grains instead of avalanches",
                 {"fraction of grains without toppling": f"{p0:.4f}"},
                 f"P(X >= x) is multiplied by the constant {1 - p0:.4f} for every x >= 1: no exponent changes")
        gm = d["extra"]["grains_moved"]
        self.add("def:mass", "Mass as topplings or as grains moved?", "grains_moved instead of mass, mu0 = 0.4",
                 {"tau_n": [self._fmt(from_fit(base["mass"])), self._fmt(from_fit(gm))],
                  "tau_n^s": [self._fmt(from_fit(base["mass"].small)) if base["mass"].small else "-",
                              self._fmt(from_fit(gm.small)) if gm.small else "-"]},
                 _shift_text(from_fit(base["mass"]), from_fit(gm), "large tau_n") + "; " +
                 (_shift_text(from_fit(base["mass"].small), from_fit(gm.small), "small tau_n^s")
                  if base["mass"].small is not None and gm.small is not None else "no small window"))
        self._note("mass", False, f"grains moved: {self._fmt(from_fit(gm))}.")
        for obs in TAU_OBS:
            s = base[obs].small
            if s is not None:
                self.add(f"def:density:{obs}", f"Small {SYMBOL[obs]}^s from the density instead of the "
                         "cumulative slope?", f"MLE of the density on the small window [{s.xmin}, {s.xmax}]",
                         {"cumulative": f"{s.estimators.get('cumulative', np.nan):.3f}",
                          "density (MLE)": f"{s.estimators.get('mle', np.nan):.3f}"},
                         f"the density slope is {'steeper' if s.estimators.get('mle', 0) > s.tau else 'shallower'} "
                         f"than the cumulative one on this window, and further from the paper's "
                         f"{paper.SMALL_AT_STAR[obs]}" if abs(s.estimators.get('mle', 0) - paper.SMALL_AT_STAR[obs]) >
                         abs(s.tau - paper.SMALL_AT_STAR[obs]) else
                         f"the density slope is closer to the paper's {paper.SMALL_AT_STAR[obs]}")
                self._note(obs, True, f"density slope {s.estimators.get('mle', np.nan):.3f}.")

    def _windows(self):
        dec = self.data["dist"][paper.MU0_STAR]["extra"].get("decades", {})
        for obs, fits in dec.items():
            if not fits:
                continue
            taus = [(f.xmin, f.xmax, f.tau, f.stat) for f in fits]
            lo = min(taus, key=lambda t: t[2])
            hi = max(taus, key=lambda t: t[2])
            large, small = paper.LARGE_04[obs], paper.SMALL_AT_STAR[obs]
            hit_l = [t for t in taus if abs(t[2] - large) <= 2 * t[3] + 0.01]
            hit_s = [t for t in taus if abs(t[2] - small) <= 2 * t[3] + 0.01]
            self.add(f"win:{obs}", f"{SYMBOL[obs]} on one-decade windows (the paper fitted by eye)",
                     "cumulative slope on every [a, 10a], a = 1, 2, 4, ...",
                     {f"[{a}, {b}]": f"{t:.3f} ± {s:.3f}" for a, b, t, s in taus},
                     f"range {lo[2]:.3f} ([{lo[0]}, {lo[1]}]) to {hi[2]:.3f} ([{hi[0]}, {hi[1]}]); "
                     f"paper's large {large} {'reached on ' + ', '.join(f'[{a}, {b}]' for a, b, *_ in hit_l) if hit_l else 'on no decade'}; "
                     f"paper's small {small} {'reached on ' + ', '.join(f'[{a}, {b}]' for a, b, *_ in hit_s) if hit_s else 'on no decade'}")
            self._note(obs, False, f"one-decade windows give {lo[2]:.3f}..{hi[2]:.3f}.")
            self._note(obs, True, f"one-decade windows give {lo[2]:.3f}..{hi[2]:.3f}"
                                  f"{'' if hit_s else f' (none reaches {small})'}.")

    def _shift(self):
        dist = self.data["dist"]
        mus = sorted(dist)
        for obs in TAU_OBS:
            for small, target in ((False, paper.LARGE_04[obs]), (True, paper.SMALL_AT_STAR[obs])):
                taus = [tau_at(dist, m, obs, small) for m in mus]
                hit = _crossing(mus, taus, target)
                sym = SYMBOL[obs] + ("^s" if small else "")
                vals = {f"{m}": self._fmt(t) for m, t in zip(mus, taus)}
                text = (f"ours equals the paper's {target} at mu0 = {hit[0]:.3f} ± {hit[1]:.3f}" if hit else
                        f"ours does not reach {target} on mu0 = {mus[0]}..{mus[-1]}")
                self.add(f"shift:{sym}", f"At which mu0 does our {sym} equal the paper's mu0 = 0.4 value?",
                         "linear interpolation on the mu0 grid; error from the tau errors", vals, text)
                self._note(obs, small, text + ".")

    def _consistency(self):
        dist = self.data["dist"]
        p = paper.scaling_relations(paper.LARGE_04["size"], paper.GEOMETRY_04["length"],
                                    paper.LARGE_04["duration"], paper.GEOMETRY_04["D_par"],
                                    paper.GEOMETRY_04["zeta"])
        self.add("paper:relations", "Do the paper's own mu0 = 0.4 numbers satisfy simple scaling?",
                 "tau_s = 1.202, tau_l = 1.578, tau_t = 1.253, D_par = 1.572, zeta = 0.572",
                 {name: f"{lhs:.3f} vs {rhs:.3f}" for name, lhs, rhs in p},
                 "; ".join(f"{name}: {'holds' if abs(lhs - rhs) <= 0.03 * 2 else 'fails'}" for name, lhs, rhs in p)
                 + " (tolerance 2 x 0.03)")
        for m in (paper.MU0_STAR, 1.0):
            if m not in dist:
                continue
            a, ex = dist[m]["analysis"], dist[m]["extra"]
            vals = {k: from_fit(v) for k, v in (("tau_s", a.exponents.get("size")), ("tau_l", a.exponents.get("length")),
                                                ("tau_t", a.exponents.get("duration")), ("D_par", a.geometry.get("D_par")),
                                                ("zeta", a.geometry.get("zeta")), ("z", ex["z"]))}
            if any(v["value"] is None for v in vals.values()):
                continue
            rel = paper.scaling_relations(vals["tau_s"]["value"], vals["tau_l"]["value"], vals["tau_t"]["value"],
                                          vals["D_par"]["value"], vals["zeta"]["value"])
            z = vals["z"]["value"]
            rel.append(("tau_l - 1 = z (tau_t - 1), t ~ l^z", vals["tau_l"]["value"] - 1,
                        z * (vals["tau_t"]["value"] - 1)))
            self.add(f"ours:relations:{m}", f"Do our mu0 = {m} numbers satisfy the same relations?",
                     ", ".join(f"{k} = {self._fmt(v)}" for k, v in vals.items()),
                     {name: f"{lhs:.3f} vs {rhs:.3f}" for name, lhs, rhs in rel},
                     "compare with the paper's row above")
            if m == paper.MU0_STAR:
                self._note("length", False, "paper's tau_l, D_par, tau_s violate tau_l - 1 = D_par (tau_s - 1) "
                                            f"({p[0][1]:.3f} vs {p[0][2]:.3f}); ours: {rel[0][1]:.3f} vs {rel[0][2]:.3f}.")

    def _rules(self):
        var = self.data["variants"]
        model = self.data.get("dist", {}).get(paper.MU0_STAR)
        entries = ([("model (MODEL.md)", model)] if model else []) + list(var.items())
        for name, v in entries:
            a = v["analysis"]
            vals = {}
            for obs in TAU_OBS:
                f = a.exponents.get(obs)
                vals[SYMBOL[obs]] = self._fmt(from_fit(f)) if f is not None else "-"
                vals[SYMBOL[obs] + "^s"] = self._fmt(from_fit(f.small)) if f is not None and f.small else "-"
            f = a.exponents.get("duration")
            vals["plateau"] = "yes" if f is not None and getattr(f, "plateau", True) else "no"
            if "mean_J" in v:
                vals["<J>"] = f"{v['mean_J']:.4f}"
            st = v["stats"]
            self.add(f"rule:{name}", "Another reading of the rules (mu0 = 0.4)",
                     f"{name}; L = {st['L']}, {st['replicas']} x {st['grains_per_replica']} grains", vals,
                     _rule_conclusion(name, vals))
        for obs in TAU_OBS:
            for small in (False, True):
                key = SYMBOL[obs] + ("^s" if small else "")
                parts = [f"{n}: {r['values'][key].split(' ±')[0]}" for n, r in
                         ((r["reading"].split(";")[0], r) for r in self.rows if r["id"].startswith("rule:"))
                         if r["values"].get(key, "-") != "-"]
                if parts:
                    self._note(obs, small, "rule readings: " + ", ".join(parts) + ".")


def _shift_text(a, b, name) -> str:
    """How far a second definition moves an estimate, in units of its combined error."""
    if a["value"] is None or b["value"] is None:
        return f"{name}: not measured"
    d = b["value"] - a["value"]
    e = math.hypot(err(a), err(b))
    return f"{name} moves by {d:+.3f} ({abs(d) / e:.1f} combined errors)" if e > 0 else f"{name} moves by {d:+.3f}"


def _rule_conclusion(name, vals) -> str:
    if name.startswith("stop=stable"):
        return "a rejected draw only delays: the avalanche is the mu0 = 1 one (abelian), no two scales"
    if name.startswith("disorder=global"):
        return "one draw per step: avalanches end at the first failed draw; not a steady pile (<J> != 1)"
    return "see values"


def _crossing(mus, taus, target):
    """mu0 where tau(mu0) crosses `target` (linear between grid points), with its error."""
    pts = [(m, t) for m, t in zip(mus, taus) if t["value"] is not None]
    for (m1, t1), (m2, t2) in zip(pts, pts[1:]):
        a, b = t1["value"] - target, t2["value"] - target
        if a == 0 or a * b < 0:
            w = a / (a - b) if a != b else 0.0
            mu = m1 + w * (m2 - m1)
            slope = (t2["value"] - t1["value"]) / (m2 - m1)
            e = math.hypot(err(t1), err(t2)) / math.sqrt(2) / abs(slope) if slope else float("nan")
            return mu, math.hypot(e, 0.5 * (m2 - m1) * 0)  # grid error not added: interpolation
    return None
