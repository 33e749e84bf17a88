/* slides_ref.c: a plain serial C implementation of the candidate-only rules.

   The yardstick of scripts/bench.py and a third, independent implementation of
   MODEL.md: it uses the same counter-based hash as taichi_slides/rng.py, so its
   records equal the engines' bit for bit (the benchmark and
   tests/test_c_reference.py compare them).  It is written the way a careful C
   programmer would write the algorithm of taichi_slides/engine.py: the same
   lists (candidates that could topple, topplers of the step, sites toppled in
   the avalanche), ordinary branches, no hand tuning.  Like the project, it keeps
   the eight observables of every recorded grain in memory and writes them out
   (raw arrays, in their stored dtypes) at the end.

   Build:  cc -O2 -o slides_ref slides_ref.c
   Usage:  slides_ref L W periodic hc sigma_c mu0_threshold memory disorder seed
                      replicas init transient grains OUT
     periodic: 0 open, 1 periodic;  mu0_threshold: floor(mu0 * 2^32);
     memory: steps (2^62 for inf);  disorder: 0 site, 1 global;
     init: 0 empty, 1 random;  transient, grains: per replica.
   OUT holds, replica-major: duration int32[R][G], size int32, mass int64,
   grains_moved int64, outflow_bottom int64, outflow_side int64, length int32,
   width int32, then heights int32[R][L*W] and grains driven int64[R].
   Prints one line: CPU seconds of the recorded grains and their topplings. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define M1 0xBF58476D1CE4E5B9ULL
#define M2 0x94D049BB133111EBULL
#define GOLDEN 0x9E3779B97F4A7C15ULL
#define DRIVE_TAG 0xD1B54A32D192ED03ULL
#define GLOBAL_SITE 0xFFFFFFFFULL
#define DRAW_MUL 0xD6E8FEB86659FD93ULL
#define RANDOM_INIT_TAG 0x5EED1A7714A1ULL
#define BOTTOM_SINK (-1)
#define SIDE_SINK (-2)

static uint64_t finalize(uint64_t z) {
    z = (z ^ (z >> 30)) * M1;
    z = (z ^ (z >> 27)) * M2;
    return z ^ (z >> 31);
}
static uint64_t combine(uint64_t h, uint64_t key) { return finalize(h ^ finalize(key + GOLDEN)); }
static uint64_t site_draw(uint64_t step_k, uint64_t site, uint64_t draw) {
    return finalize(step_k + site * GOLDEN + draw * DRAW_MUL);
}

/* model */
static int L, W, N, hc, sigma_c, disorder;
static int64_t thr, memory;
static uint64_t seed;
static int *down_left, *down_right, *up_a, *up_b, *row;

/* one replica's lattice and work lists */
static int *h, *count, *delta, *row_count;
static int64_t *stamp;
static int *active, *next_active, *top_site, *top_left, *top_right, *toppled;
static int64_t clock_now, grain_index;
static int64_t topplings_recorded;

typedef struct {
    int32_t duration, size, length, width;
    int64_t mass, moved, out_bottom, out_side;
} Record;

static void *xmalloc(size_t n) {
    void *p = calloc(n ? n : 1, 1);
    if (!p) { fprintf(stderr, "slides_ref: out of memory\n"); exit(1); }
    return p;
}

static void build_lattice(int periodic) {
    down_left = xmalloc(N * sizeof(int)); down_right = xmalloc(N * sizeof(int));
    up_a = xmalloc(N * sizeof(int)); up_b = xmalloc(N * sizeof(int)); row = xmalloc(N * sizeof(int));
    for (int i = 0; i < L; i++)
        for (int j = 0; j < W; j++) {
            int s = i * W + j, odd = i & 1;
            int jj[2] = {j - 1 + odd, j + odd};
            int *down[2] = {down_left, down_right}, *up[2] = {up_a, up_b};
            row[s] = i;
            for (int k = 0; k < 2; k++) {
                int c = jj[k];
                if (periodic) c = ((c % W) + W) % W;
                int inside = periodic || (c >= 0 && c < W);
                down[k][s] = i == L - 1 ? BOTTOM_SINK : inside ? (i + 1) * W + c : SIDE_SINK;
                up[k][s] = (i == 0 || !inside) ? -1 : (i - 1) * W + c;
            }
        }
}

static int height(int x) { return x >= 0 ? h[x] : 0; }

static int unstable(int s) {
    int hs = h[s];
    return hs >= hc || hs - height(down_left[s]) >= sigma_c || hs - height(down_right[s]) >= sigma_c;
}

/* rules (i) and (ii) for site s at the heights of time t (MODEL.md, "One step") */
static void decide(int s, uint64_t step_k, int *to_left, int *to_right, int *diffused) {
    int dl = down_left[s], dr = down_right[s];
    int hs = h[s], hl = height(dl), hr = height(dr);
    int l_sink = dl < 0, r_sink = dr < 0, same = dl == dr && dl >= 0;
    int d = 0;
    if (hs >= hc) {
        uint64_t key = disorder ? GLOBAL_SITE : (uint64_t)s;
        d = (int64_t)(site_draw(step_k, key, 0) >> 32) < thr;
    }
    int own = hs - 2 * d;
    int left = l_sink ? 0 : hl + d, right = r_sink ? 0 : hr + d;
    if (same) left = right = hl + 2 * d;
    int tl = d, tr = d, draw = 0;
    while (own - left >= sigma_c || own - right >= sigma_c) {
        int go_left = own - left > own - right;
        if (own - left == own - right)
            go_left = (site_draw(step_k, (uint64_t)s, (uint64_t)++draw) >> 63) == 0;
        own--;
        if (go_left) { tl++; if (!l_sink) left++; }
        else { tr++; if (!r_sink) right++; }
        if (same) left = right = hl + tl + tr;
    }
    *to_left = tl; *to_right = tr; *diffused = d;
}

/* mark y affected at time T1; list it if it could topple (once per site and step) */
static void affect(int y, int64_t T1, int *n) {
    if (y < 0 || stamp[y] == T1) return;
    stamp[y] = T1;
    if (unstable(y)) next_active[(*n)++] = y;
}

static Record avalanche(int replica) {
    Record rec = {0};
    uint64_t grain_k = combine(combine(finalize(seed), (uint64_t)replica), (uint64_t)grain_index);
    uint64_t low = combine(grain_k, DRIVE_TAG) & 0xFFFFFFFFULL;
    int landing = (int)((low * (uint64_t)W) >> 32);
    h[landing]++;
    int64_t T0 = clock_now + 1;
    stamp[landing] = T0;
    int n_act = 0;
    if (unstable(landing)) active[n_act++] = landing;
    int64_t t = 0, diffusion = 0;
    while (n_act > 0) {
        uint64_t step_k = combine(grain_k, (uint64_t)t);
        int n_top = 0;
        for (int k = 0; k < n_act; k++) {
            int s = active[k], tl, tr, d;
            decide(s, step_k, &tl, &tr, &d);
            if (tl + tr > 0) {
                top_site[n_top] = s; top_left[n_top] = tl; top_right[n_top] = tr; n_top++;
                diffusion += d;
            }
        }
        if (n_top == 0) break;
        for (int k = 0; k < n_top; k++) {  /* all moves at once */
            int s = top_site[k], tl = top_left[k], tr = top_right[k];
            int x[2] = {down_left[s], down_right[s]}, got[2] = {tl, tr};
            h[s] -= tl + tr;
            delta[s] -= tl + tr;
            for (int side = 0; side < 2; side++) {
                if (x[side] >= 0) { h[x[side]] += got[side]; delta[x[side]] += got[side]; }
                else if (x[side] == BOTTOM_SINK) rec.out_bottom += got[side];
                else rec.out_side += got[side];
            }
            if (++count[s] == 1) {
                toppled[rec.size++] = s;
                if (row[s] + 1 > rec.length) rec.length = row[s] + 1;
            }
            rec.moved += tl + tr;
        }
        rec.mass += n_top;
        /* sites whose height changed, and the sites feeding them, are affected */
        int64_t T1 = T0 + t + 1;
        int n_next = 0;
        for (int k = 0; k < n_top; k++) {
            int s = top_site[k];
            int x[3] = {s, down_left[s], down_right[s]};
            for (int m = 0; m < 3; m++) {
                int y = x[m];
                if (y >= 0 && delta[y] != 0) {
                    delta[y] = 0;
                    affect(y, T1, &n_next);
                    affect(up_a[y], T1, &n_next);
                    affect(up_b[y], T1, &n_next);
                }
            }
        }
        /* unaffected candidates stay while their memory lasts (their heights did not change) */
        for (int k = 0; k < n_act; k++) {
            int s = active[k];
            if (stamp[s] != T1 && T1 - stamp[s] < memory) next_active[n_next++] = s;
        }
        int *tmp = active; active = next_active; next_active = tmp;
        n_act = n_next;
        t++;
    }
    clock_now = T0 + t + 1;
    rec.duration = (int32_t)t;
    for (int k = 0; k < rec.size; k++) {
        int c = ++row_count[row[toppled[k]]];
        if (c > rec.width) rec.width = c;
    }
    for (int k = 0; k < rec.size; k++) {
        row_count[row[toppled[k]]] = 0;
        count[toppled[k]] = 0;
    }
    grain_index++;
    return rec;
}

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);  /* CPU time: the host is shared */
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc != 15) {
        fprintf(stderr, "usage: slides_ref L W periodic hc sigma_c mu0_threshold memory disorder "
                        "seed replicas init transient grains OUT\n");
        return 2;
    }
    L = atoi(argv[1]); W = atoi(argv[2]); int periodic = atoi(argv[3]);
    hc = atoi(argv[4]); sigma_c = atoi(argv[5]);
    thr = strtoll(argv[6], NULL, 10); memory = strtoll(argv[7], NULL, 10);
    disorder = atoi(argv[8]); seed = strtoull(argv[9], NULL, 10);
    int R = atoi(argv[10]), init = atoi(argv[11]);
    long long transient = strtoll(argv[12], NULL, 10), G = strtoll(argv[13], NULL, 10);
    const char *out = argv[14];
    if (L < 1 || W < 1 || R < 1 || transient < 0 || G < 0) { fprintf(stderr, "slides_ref: bad arguments\n"); return 2; }
    N = L * W;
    build_lattice(periodic);
    int *heights = xmalloc((size_t)R * N * sizeof(int));
    int64_t *grains = xmalloc(R * sizeof(int64_t));
    if (init) {  /* state.random_heights: i.i.d. uniform in 0 .. min(hc, sigma_c) - 1 */
        uint64_t key = finalize(seed ^ RANDOM_INIT_TAG), m = hc < sigma_c ? hc : sigma_c;
        for (uint64_t i = 0; i < (uint64_t)R * N; i++)
            heights[i] = (int)((((finalize(finalize(i + key) ^ key)) >> 32) * m) >> 32);
    }
    count = xmalloc(N * sizeof(int)); delta = xmalloc(N * sizeof(int));
    row_count = xmalloc(L * sizeof(int)); stamp = xmalloc(N * sizeof(int64_t));
    active = xmalloc((N + 1) * sizeof(int)); next_active = xmalloc((N + 1) * sizeof(int));
    top_site = xmalloc(N * sizeof(int)); top_left = xmalloc(N * sizeof(int));
    top_right = xmalloc(N * sizeof(int)); toppled = xmalloc(N * sizeof(int));
    int32_t *duration = xmalloc((size_t)R * G * 4), *size = xmalloc((size_t)R * G * 4);
    int32_t *length = xmalloc((size_t)R * G * 4), *width = xmalloc((size_t)R * G * 4);
    int64_t *mass = xmalloc((size_t)R * G * 8), *moved = xmalloc((size_t)R * G * 8);
    int64_t *out_bottom = xmalloc((size_t)R * G * 8), *out_side = xmalloc((size_t)R * G * 8);
    double recording = 0;
    for (int r = 0; r < R; r++) {  /* replicas one after another: serial C */
        h = heights + (size_t)r * N;
        memset(stamp, 0xff, N * sizeof(int64_t));  /* -1: never affected */
        clock_now = 0; grain_index = 0;
        for (long long g = 0; g < transient; g++) avalanche(r);
        double t0 = now_seconds();
        for (long long g = 0; g < G; g++) {
            Record rec = avalanche(r);
            topplings_recorded += rec.mass;
            size_t k = (size_t)r * G + g;
            duration[k] = rec.duration; size[k] = rec.size; mass[k] = rec.mass; moved[k] = rec.moved;
            out_bottom[k] = rec.out_bottom; out_side[k] = rec.out_side;
            length[k] = rec.length; width[k] = rec.width;
        }
        recording += now_seconds() - t0;
        grains[r] = grain_index;
    }
    FILE *f = fopen(out, "wb");
    if (!f) { perror(out); return 1; }
    size_t n = (size_t)R * G;
    fwrite(duration, 4, n, f); fwrite(size, 4, n, f); fwrite(mass, 8, n, f); fwrite(moved, 8, n, f);
    fwrite(out_bottom, 8, n, f); fwrite(out_side, 8, n, f); fwrite(length, 4, n, f); fwrite(width, 4, n, f);
    fwrite(heights, 4, (size_t)R * N, f); fwrite(grains, 8, R, f);
    if (fclose(f) != 0) { perror(out); return 1; }
    printf("%.6f %lld\n", recording, (long long)topplings_recorded);
    return 0;
}
