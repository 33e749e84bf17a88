"""The numbers Tadić's paper states (paper/tadic_landslides.tex), and the exact
Dhar-Ramaswamy values of the mu0 = 1 limit, as plain data for the reproduction
(`taichi_slides.paper`).

Each entry says where in the paper the number stands.  Exponents are in the
paper's (and MODEL.md's) convention: P(X >= x) ~ x^(1 - tau), i.e. a density
~ x^-tau; the paper writes P(l) ~ l^-tau_l for lengths, read here the same way.
The paper gives an error only for the three geometry numbers (+-0.03); for the
others none is stated, and none is assumed.
"""
from fractions import Fraction

# mu0 = 0.4, L = 128, open sides, hc = 2, sigma_c = 8 (Sec. III)
LARGE_04 = {"duration": 1.253, "size": 1.202, "mass": 1.190}
GEOMETRY_04 = {"length": 1.578, "D_par": 1.572, "zeta": 0.572}
GEOMETRY_ERROR = 0.03
SMALL_AT_STAR = {"duration": 1.92, "size": 1.67, "mass": 1.45}   # "at mu0 = mu0*"
MU0_STAR = 0.4
HIMALAYA_TAU_M = (0.19, 0.23)   # Ref. Noever, compared with tau_n - 1 for 0.4 < mu0 < 0.5
FIG8_MEANS = {1.0: 0.9972, 0.7: 1.0004, 0.4: 0.9935, 0.3: 0.9892}
FIG8_SLOPE_BOUND = 1e-5         # "slopes of the dashed lines are smaller than 1e-5"
SIGMA_C = 8

# mu0 = 1: the deterministic directed model of Dhar and Ramaswamy (exact)
EXACT_MU0_1 = {"duration": Fraction(3, 2), "size": Fraction(4, 3), "length": Fraction(3, 2),
               "D_par": Fraction(3, 2), "zeta": Fraction(1, 2), "mean_height": Fraction(1, 2)}

# Parameter lists of the figures
FIG2_MU0 = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5)        # plus 0.4, the value studied in the text
FIG3_MU0 = (1.0, 0.8, 0.7, 0.6, 0.5)
FIG4_L = (12, 24, 48, 96, 192)                    # Figs. 4, 5, 7 at mu0 = 0.7, open
FIG6_MU0 = (1.0, 0.8, 0.6, 0.4, 0.2)              # L = 48, periodic
FIG8_MU0 = (1.0, 0.7, 0.4, 0.3)                   # L = 54, periodic


def scaling_relations(tau_s, tau_l, tau_t, D_par, zeta):
    """Relations that simple scaling of directed avalanches implies, as (name, lhs, rhs).

    With s ~ l^D_par and l the only scale, P(s) ds = P(l) dl gives
    tau_l - 1 = D_par (tau_s - 1); a compact avalanche of length l and width
    l^zeta has s ~ l^(1 + zeta), so D_par = 1 + zeta; with t ~ l (one row per
    step, as at mu0 = 1), tau_t = tau_l.  All three hold for the exact mu0 = 1
    values (1/2 = 3/2 * 1/3, 3/2 = 1 + 1/2, 3/2 = 3/2).
    """
    return [("tau_l - 1 = D_par (tau_s - 1)", tau_l - 1, D_par * (tau_s - 1)),
            ("D_par = 1 + zeta", D_par, 1 + zeta),
            ("tau_t = tau_l (t ~ l)", tau_t, tau_l)]
