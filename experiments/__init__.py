"""Experiment scripts: each reproduces a study and writes figures (PNG) and tables (CSV/JSON) to results/."""

import os

# XLA's CPU linear algebra (the conic fits' SVDs among it) calls LAPACK in scipy's OpenBLAS, whose own threads,
# on top of XLA's, wait on descheduled threads where the cores are shared: the conic fit's 800 × 203 SVD took
# 0.06-2.3 s with OpenBLAS's default threads at a load of 7 on 2 cores, 6-15 ms with one thread. Set here, before
# numpy or scipy loads OpenBLAS (a study's imports, or the main job's children, which inherit it); a value the
# caller set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Every experiment module, in the order of the results page. Each defines `main(argv)`.
EXPERIMENTS: tuple[str, ...] = (
    "momentum_schemes",
    "threshold_study",
    "synthesis_demo",
    "weight_fitting",
    "recovery_paper",
    "conic_noise",
)

# Studies that run alone only (`python -m experiments.NAME`, with the same flags and summary.md), not in the
# main job: rig_calibration's default run compiles two calibrations and a bound of forward_project's
# linearisation, over a minute on 2 cores before its first trial, beyond the main job's 5-minute budget.
STANDALONE: tuple[str, ...] = ("rig_calibration",)

# The order `python -m experiments` starts them in, the longest default run first (measured on 2 cores), so
# that studies run side by side finish close together.
LONGEST_FIRST: tuple[str, ...] = (
    "conic_noise",
    "recovery_paper",
    "weight_fitting",
    "synthesis_demo",
    "threshold_study",
    "momentum_schemes",
)
