"""Shared plumbing for the experiment scripts: command line, output folder, progress, tables.

The packages compute, the experiments show: plotting and file-writing helpers live here, not in jaxmirror or
jaxmotion.
"""

import argparse
import csv
import json
import pathlib
from collections.abc import Callable, Iterable, Sequence

import jax
import matplotlib

# Importing jaxmotion switches on JAX's persistent compilation cache (jaxmotion/_cache.py) for every study, the
# jaxmirror ones too: studies run in their own processes share compiled programs through it, and a second run
# of the main job skips the compilations.
import jaxmotion  # noqa: F401

matplotlib.use("Agg")

from tqdm.auto import tqdm  # noqa: E402

RESULTS_ROOT = pathlib.Path(__file__).resolve().parent.parent / "results"


def parser(name: str, description: str) -> argparse.ArgumentParser:
    """The common command line of every experiment: `--out`, `--quick` or `--full`, `--data`, `--seed`."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=description)
    p.add_argument(
        "--out",
        type=pathlib.Path,
        default=RESULTS_ROOT / name,
        help=f"folder for figures and tables (default: results/{name})",
    )
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a reduced run, for smoke tests")
    size.add_argument(
        "--full", action="store_true", help="the paper-grade size (slower; see README for times)"
    )
    p.add_argument(
        "--data",
        type=pathlib.Path,
        default=None,
        help="motion-capture folder (default: $JAXMOTION_MOCAP or the sample data in jaxmotion/data)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed")
    return p


def parse(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse the arguments, switch on float64 and create the output folder."""
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def progress(iterable: Iterable, desc: str, total: int | None = None) -> Iterable:
    """A progress bar on stderr."""
    return tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True)


def write_csv(path: pathlib.Path, rows: Sequence[dict]) -> pathlib.Path:
    """Write a list of flat dicts as CSV, columns in the order of the first row."""
    if not rows:
        raise ValueError(f"no rows to write to {path}")
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def write_json(path: pathlib.Path, obj) -> pathlib.Path:
    """Write JSON, converting numpy and JAX scalars and arrays."""

    def default(x):
        if hasattr(x, "tolist"):
            return x.tolist()
        raise TypeError(f"cannot write {type(x)} to JSON")

    with open(path, "w") as f:
        json.dump(obj, f, indent=2, default=default)
    return path


def savefig(fig, path: pathlib.Path) -> pathlib.Path:
    """Save a matplotlib figure as PNG and close it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def markdown_table(rows: Sequence[dict], digits: int = 3) -> str:
    """A list of flat dicts as a Markdown table, columns in the order of the first row; floats rounded."""
    cell = lambda v: f"{v:.{digits}g}" if isinstance(v, float) else str(v)
    header = list(rows[0])
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(cell(r[k]) for k in header) + " |" for r in rows]
    return "\n".join(lines)


def write_summary(out: pathlib.Path, title: str, sections: Sequence[str]) -> pathlib.Path:
    """Write the study's `summary.md`: a `## title` section, then the given Markdown blocks.

    The contract `python -m experiments` relies on to build `results/README.md`: links and images are
    relative to the study's own folder (`![fig](fig4.png)`), and headings below the title use `###`.
    """
    text = f"## {title}\n\n" + "\n\n".join(block.strip() for block in sections) + "\n"
    path = out / "summary.md"
    path.write_text(text)
    return path


def script(main: Callable[[Sequence[str] | None], object]) -> None:
    """Entry point for `python -m experiments.NAME`."""
    main(None)
