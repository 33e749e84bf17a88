"""A third, pure-Python implementation of docs/MODEL.md for tiny lattices.

Written from docs/MODEL.md, with dictionaries, sharing with the package only the
random numbers (the RNG twins, the 32-bit mu0 threshold of docs/MODEL.md's
"Decision (the rule (i) draw)", and the integer form of `memory`), so that the draws agree: it
checks the Taichi rule and both Taichi engines, not just one against the other.

It knows both models of docs/MODEL.md: tadic, and scsm ("A second model": rule (i)
off, the critical slope of a step drawn between sigma_1 and sigma_2 by draw 0, in
rule (i)'s place, with the same 32-bit threshold of p), and its second rule, redraw =
toppling ("When the critical slope is redrawn": each site holds a threshold until it
topples; a toppling moves one grain and redraws it), with the draw keys docs/MODEL.md states.
"""
from taichi_slides import rng

BOTTOM, SIDE = "bottom", "side"


# docs/MODEL.md, "Draw keys" of redraw = toppling: the start's key absorbs this tag where a
# grain's key absorbs its index
START_TAG = 0xF0C0_5A1E_0000_0001


class Oracle:
    def __init__(self, config, seed, heights, replica=0, grains=0, thresholds=None):
        self.c, self.seed, self.replica, self.grains = config, seed, replica, grains
        self.h = {(i, j): int(heights[i][j]) for i in range(config.L) for j in range(config.W)}
        self.scsm = config.model == "scsm"
        self.held = self.scsm and config.redraw == "toppling"
        self.thr = config.p_threshold if self.scsm else config.mu0_threshold
        if self.held:
            start = rng.combine_py(rng.combine_py(rng.finalize_py(seed), replica), START_TAG)
            if thresholds is None:  # each site's first threshold: draw 0 under the start key
                thresholds = [[self.draw_threshold(start, (i, j)) for j in range(config.W)]
                              for i in range(config.L)]
            self.theta = {(i, j): int(thresholds[i][j]) for i in range(config.L) for j in range(config.W)}
            self.relax_steps = self.relax_start(start)

    def draw_threshold(self, key, x):
        return self.c.sigma_1 if rng.site_draw_py(key, self.site_index(x), 0) >> 32 < self.thr else self.c.sigma_2

    def topples_held(self, x):
        left, right = self.down(*x)
        return max(self.h[x] - self.height(left), self.h[x] - self.height(right)) >= self.theta[x]

    def decide_held(self, x, step_k):
        """redraw = toppling: (to_left, to_right, next threshold or None)."""
        if not self.topples_held(x):
            return 0, 0, None
        left, right = self.down(*x)
        hl, hr = self.height(left), self.height(right)
        if hl == hr:
            go_left = (rng.site_draw_py(step_k, self.site_index(x), 1) >> 63) == 0
        else:
            go_left = hl < hr
        return (1, 0, self.draw_threshold(step_k, x)) if go_left else (0, 1, self.draw_threshold(step_k, x))

    def relax_start(self, start):
        """An unstable start relaxes, unrecorded: all sites decide each step t (key
        step_key(start, t)), all moves at once."""
        t = 0
        while True:
            step_k = rng.step_key_py(start, t)
            moves = {x: self.decide_held(x, step_k) for x in self.h}
            moves = {x: m for x, m in moves.items() if m[0] + m[1]}
            if not moves:
                return t
            self.apply(moves, {"outflow_bottom": 0, "outflow_side": 0})
            t += 1

    def apply(self, moves, rec):
        for x, (tl, tr, nxt) in moves.items():
            self.h[x] -= tl + tr
            for nb, n in zip(self.down(*x), (tl, tr)):
                if nb == BOTTOM:
                    rec["outflow_bottom"] += n
                elif nb == SIDE:
                    rec["outflow_side"] += n
                else:
                    self.h[nb] += n
            if self.held:
                self.theta[x] = nxt

    def down(self, i, j):
        """Left and right downward neighbours: a site (i, j) or a sink name."""
        cols = (j - 1, j) if i % 2 == 0 else (j, j + 1)
        out = []
        for jj in cols:
            if i == self.c.L - 1:
                out.append(BOTTOM)
            elif self.c.boundary == "periodic":
                out.append((i + 1, jj % self.c.W))
            elif 0 <= jj < self.c.W:
                out.append((i + 1, jj))
            else:
                out.append(SIDE)
        return out

    def height(self, x):
        return 0 if x in (BOTTOM, SIDE) else self.h[x]

    def site_index(self, x):
        return x[0] * self.c.W + x[1]

    def decide(self, x, step_k):
        """(to_left, to_right, d) from the heights at time t."""
        c = self.c
        left, right = self.down(*x)
        h = self.h[x]
        d = 0
        site = rng.GLOBAL_SITE if c.disorder == "global" else self.site_index(x)
        if self.scsm:
            # no rule (i); a site whose larger slope reaches sigma_1 draws its critical slope:
            # loose (sigma_1) when u < p, else firm (sigma_2)
            sigma = c.sigma_2
            if max(h - self.height(left), h - self.height(right)) >= c.sigma_1:
                if rng.site_draw_py(step_k, site, 0) >> 32 < self.thr:
                    sigma = c.sigma_1
        else:
            sigma = c.sigma_c
            if h >= c.hc:
                u = rng.site_draw_py(step_k, site, 0) >> 32
                d = 1 if u < self.thr else 0
        own = h - 2 * d
        local = {}
        for nb in (left, right):
            if nb not in (BOTTOM, SIDE):
                local[nb] = self.h[nb]
        for nb in local:  # the same site twice (periodic W = 1) gets both shares
            local[nb] += d * [left, right].count(nb)
        sent = {"left": d, "right": d}
        draw = 0

        def view(nb):
            return 0 if nb in (BOTTOM, SIDE) else local[nb]
        while own - view(left) >= sigma or own - view(right) >= sigma:
            sl, sr = own - view(left), own - view(right)
            if sl == sr:
                draw += 1
                go = "left" if (rng.site_draw_py(step_k, self.site_index(x), draw) >> 63) == 0 else "right"
            else:
                go = "left" if sl > sr else "right"
            own -= 1
            sent[go] += 1
            nb = left if go == "left" else right
            if nb not in (BOTTOM, SIDE):
                local[nb] += 1
        return sent["left"], sent["right"], d

    def drop(self, column=None):
        """Drive one grain and relax it; returns the record dict."""
        c = self.c
        gk = rng.grain_key_py(self.seed, self.replica, self.grains)
        j = rng.drive_column_py(gk, c.W) if column is None else column
        self.h[(0, j)] += 1
        last_affected = {(0, j): 0}
        counts = {}
        rec = dict(duration=0, size=0, mass=0, grains_moved=0, outflow_bottom=0, outflow_side=0,
                   length=0, width=0)
        memory = c.memory_steps
        t = 0
        self.trace = []     # per step: {site: (to_left, to_right, d)}
        self.affected = [{(0, j)}]  # per step t: the sites affected at t
        self.supercritical = []     # per step: candidates with h >= hc
        while True:
            step_k = rng.step_key_py(gk, t)
            candidates = [x for x, a in last_affected.items() if t - a < memory]
            moves = {}
            self.supercritical.append(set() if self.scsm else {x for x in candidates if self.h[x] >= c.hc})
            for x in candidates:
                m = self.decide_held(x, step_k) if self.held else self.decide(x, step_k)
                if m[0] + m[1] > 0:
                    moves[x] = m
            self.trace.append(moves)
            if not moves:
                break
            before = dict(self.h)
            self.apply(moves, rec)
            for x, (tl, tr, _) in moves.items():
                counts[x] = counts.get(x, 0) + 1
                rec["mass"] += 1
                rec["grains_moved"] += tl + tr
            changed = {x for x in self.h if self.h[x] != before[x]}
            self.affected.append(set())
            for x in self.h:
                if x in changed or any(nb in changed for nb in self.down(*x)):
                    last_affected[x] = t + 1
                    self.affected[-1].add(x)
            t += 1
        rec["duration"] = t
        rec["size"] = len(counts)
        if counts:
            rec["length"] = 1 + max(i for i, _ in counts)
            rows = {}
            for i, _ in counts:
                rows[i] = rows.get(i, 0) + 1
            rec["width"] = max(rows.values())
        self.counts = counts
        self.grains += 1
        return rec

    def heights(self):
        return [[self.h[(i, j)] for j in range(self.c.W)] for i in range(self.c.L)]

    def thresholds(self):
        return [[self.theta[(i, j)] for j in range(self.c.W)] for i in range(self.c.L)]
