"""Experiment scripts: each reproduces a study and writes figures (PNG) and tables (CSV/JSON) to results/."""

# Every experiment module, in the order of the results page. Each defines `main(argv)`.
EXPERIMENTS: tuple[str, ...] = (
    "momentum_schemes",
    "threshold_study",
    "synthesis_demo",
    "weight_fitting",
    "recovery_paper",
    "conic_noise",
)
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
