"""Experiment scripts: each reproduces a study and writes figures (PNG) and tables (CSV/JSON) to results/."""

# Every experiment module, in the order `python -m experiments` runs them. Each defines `main(argv)`.
EXPERIMENTS: tuple[str, ...] = (
    "momentum_schemes",
    "threshold_study",
    "synthesis_demo",
    "weight_fitting",
    "recovery_paper",
    "conic_noise",
    "rig_calibration",
)
