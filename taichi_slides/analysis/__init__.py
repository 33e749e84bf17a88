"""Statistics of records: distributions, exponents with statistical and systematic errors.

Pure functions of NumPy arrays (and of `Pool`, a plain container of arrays);
nothing here reads files, plots or imports Taichi.  `taichi_slides.analyze` is
the command line on top of it.  Every public name is importable from here
(`from taichi_slides.analysis import fit_exponent`); each lives in the module
of its job, which documents its conventions:

=================  ==========================================================
`bootstrap`        chains, blocks, the block bootstrap (stat), `systematic`
                   (sys), `Estimate`, `AnalysisError`; the conventions
`tally`            events as exact integer counts per (block, value): what the
                   estimators sum over, built at once or chunk by chunk
`histograms`       per-block histograms on integer log bins, log-binned densities
`estimators`       MLE and cumulative-slope estimators of tau on a window
`windows`          effective exponents, the window rule, families of windows
`distributions`    exponents tau with stat and sys (`fit_exponent`)
`geometry`         conditional means <y | x> ~ x^e (D_par, zeta)
`outflow`          the outflow J: intervals between events, J(t)
`state`            mean height and slope of the pile (final states, over a run)
`scaling`          across L: moment analysis, data collapses
`pooling`          runs pooled into chains (`Pool`), by configuration and by L;
                   the same pooled as tallies from streamed records (`PoolTallies`)
`transition`       mu0* over a grid of mu0, the exponential fit of Fig. 6
`convergence`      whether an extrapolation converged (a value, a bound or a
                   range); the scaling verdict as an equivalence test
`fss`              finite-size scaling local in L: pairs and triples of L,
                   extrapolation, the cutoff cross-check, the scaling verdict
`bounds`           the exact bounds on the extrapolated exponents, each as a
                   distance in total errors of the relation itself
`criticality`      mu0* from crossings of successive L, nu, beta/nu or a
                   crossover; the row profile <h>(i): constant or tail
`pipeline`         the whole analysis of a pool and of pools across L
`transition_scan`  a transition across L from ratios that can cross: crossings,
                   their drift, 1/nu, susceptibility peaks, the decision rule
`negative_control` a synthetic critical phase (validation: no transition)
`dp_control`       directed site percolation on the brick lattice (validation:
                   the known transition)
=================  ==========================================================

The table is the dependency order: each module imports only modules listed
before it (`bootstrap`, the lowest layer, imports none; `pipeline`, the top,
most), so there are no cycles (tests/test_imports.py checks the order).  A
constant (BLOCKS, MIN_TAIL, ...) is read from the module that defines it: the
name here is a copy, so a test that changes one patches that module
(`analysis.windows.MIN_TAIL`, not `analysis.MIN_TAIL`).
"""
from .bootstrap import (BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, block_index, bootstrap_weights,
                        mean_per_grain, systematic)
from .tally import JointTally, Tally, joint_tally, tally
from .histograms import PER_DECADE, BlockHistogram, block_histogram, log_binned_density
from .estimators import binned_mle_tau, mle_tau
from .windows import (EFF_PER_DECADE, FAMILY_FACTORS, FAMILY_MIN_SPAN, LARGE_XMIN, MIN_TAIL, MIN_WINDOW_EVENTS,
                      MIN_WINDOW_VALUES, PLATEAU_TOL, TWO_SCALE, Effective, Windows, choose_windows,
                      effective_exponents, window_family)
from .distributions import (FAMILY_TAIL, ExponentFit, PowerLawFit, cumulative, fit_cumulative, fit_exponent,
                            fit_power_law, window_estimate)
from .geometry import CORRECTION_OMEGA, ScalingFit, conditional_mean, fit_conditional, fit_scaling
from .outflow import (CURRENT_WINDOW, CurrentSeries, WindowSums, current_series, interval_tally, mean_interval,
                      outflow_current, window_sums)
from .state import (BLOCK_TAU, STEADY_SIGMA, height_series, integrated_time, state_means, steady_state_check,
                    time_mean_height)
from .scaling import (L0, LINEAR_Q_MIN, MOMENT_Q, X0, Collapse, MomentAnalysis, collapse, linear_part, log_moments,
                      moment_analysis, multifractal_spectrum, sigma_of)
from .pooling import (ANALYSED_FIELDS, Pool, PoolTallies, TallyBuilder, avalanches, group_runs, pool_fields,
                      pool_runs, tally_pool)
from .transition import MU0_CRITERIA, ExponentialFit, fit_exponential, mu0_star
from .fss import (COLLAPSED, CONVERGE_RULE, FSS_OBSERVABLES, OMEGA_BRACKET, OMEGA_SCAN, Q_RANGES, QUANTILE_P,
                  VERDICT_RULE, Convergence, Extrapolation, Local, ObservableFSS, check_sizes, convergence,
                  extrapolate, fss_observable, fss_pools, mean_growth, quantile_growth,
                  scaled_quantile_growth, scaling_verdict, SCALED_P0)
from .bounds import BOUND_SIGMAS, Bound, combine, exact_bounds, paper_curvature
from .criticality import (TAIL_CHI2, TAIL_SIGMA, Y_BRACKET, crossings, fit_profile, order_and_ratio, row_profile,
                          transition_finding)
from .pipeline import GEOMETRY, OBSERVABLES, PoolAnalysis, analyze_pool, analyze_sizes, spanning_fraction

__all__ = [
    "BLOCKS", "BOOTSTRAP", "SEED", "AnalysisError", "Estimate", "block_index", "bootstrap_weights",
    "mean_per_grain", "systematic",
    "JointTally", "Tally", "joint_tally", "tally",
    "PER_DECADE", "BlockHistogram", "block_histogram", "log_binned_density",
    "binned_mle_tau", "mle_tau",
    "EFF_PER_DECADE", "FAMILY_FACTORS", "FAMILY_MIN_SPAN", "LARGE_XMIN", "MIN_TAIL", "MIN_WINDOW_EVENTS",
    "MIN_WINDOW_VALUES", "PLATEAU_TOL", "TWO_SCALE", "Effective", "Windows", "choose_windows",
    "effective_exponents", "window_family",
    "FAMILY_TAIL", "ExponentFit", "PowerLawFit", "cumulative", "fit_cumulative", "fit_exponent",
    "fit_power_law", "window_estimate",
    "CORRECTION_OMEGA", "ScalingFit", "conditional_mean", "fit_conditional", "fit_scaling",
    "CURRENT_WINDOW", "CurrentSeries", "WindowSums", "current_series", "interval_tally", "mean_interval",
    "outflow_current", "window_sums",
    "state_means", "time_mean_height", "BLOCK_TAU", "STEADY_SIGMA", "height_series", "integrated_time",
    "steady_state_check",
    "L0", "LINEAR_Q_MIN", "MOMENT_Q", "X0", "Collapse", "MomentAnalysis", "collapse", "linear_part", "log_moments",
    "moment_analysis", "multifractal_spectrum", "sigma_of",
    "ANALYSED_FIELDS", "Pool", "PoolTallies", "TallyBuilder", "avalanches", "group_runs", "pool_fields",
    "pool_runs", "tally_pool",
    "MU0_CRITERIA", "ExponentialFit", "fit_exponential", "mu0_star",
    "COLLAPSED", "FSS_OBSERVABLES", "OMEGA_BRACKET", "OMEGA_SCAN", "Q_RANGES", "QUANTILE_P", "VERDICT_RULE",
    "Extrapolation", "Local", "ObservableFSS", "check_sizes", "extrapolate", "fss_observable", "fss_pools",
    "quantile_growth", "scaled_quantile_growth", "SCALED_P0", "CONVERGE_RULE", "Convergence", "convergence",
    "mean_growth", "paper_curvature", "scaling_verdict",
    "BOUND_SIGMAS", "Bound", "combine", "exact_bounds",
    "TAIL_CHI2", "TAIL_SIGMA", "Y_BRACKET", "crossings", "fit_profile", "order_and_ratio", "row_profile",
    "transition_finding",
    "GEOMETRY", "OBSERVABLES", "PoolAnalysis", "analyze_pool", "analyze_sizes", "spanning_fraction",
]
