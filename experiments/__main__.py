"""Run every experiment: `python -m experiments [--quick | --full] [--out DIR] [--data DIR] [--only NAME ...]`.

Each study writes its figures, tables and a `summary.md` into `OUT/NAME/`; the run ends by assembling the
summaries of the studies it ran, in `EXPERIMENTS` order, into one page, `OUT/README.md`.
"""

import argparse
import importlib
import os
import pathlib
import re
import sys
import time

from experiments import EXPERIMENTS
from experiments._common import RESULTS_ROOT, progress


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    p.add_argument("--out", type=pathlib.Path, default=RESULTS_ROOT, help="results root (default: results/)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="reduced runs, for smoke tests")
    size.add_argument("--full", action="store_true", help="every study at its paper-grade size (slower)")
    p.add_argument("--data", type=pathlib.Path, default=None, help="motion-capture folder")
    p.add_argument("--only", nargs="+", choices=EXPERIMENTS, default=None, help="run only these")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    args = p.parse_args(argv)
    if args.list:
        print("\n".join(EXPERIMENTS))
        return 0
    names = [n for n in EXPERIMENTS if n in (args.only or EXPERIMENTS)]
    failures, seconds = [], {}
    for name in progress(names, desc="experiments"):
        forwarded = ["--out", str(args.out / name)] + (["--quick"] if args.quick else [])
        forwarded += ["--full"] if args.full else []
        if args.data is not None:
            forwarded += ["--data", str(args.data)]
        start = time.perf_counter()
        print(f"== {name}", flush=True)
        try:
            importlib.import_module(f"experiments.{name}").main(forwarded)
        except Exception as error:  # one failed study should not hide the others' results
            failures.append(name)
            print(f"!! {name} failed: {type(error).__name__}: {error}", file=sys.stderr)
            continue
        seconds[name] = time.perf_counter() - start
        print(f"   {name} done in {seconds[name]:.1f} s -> {args.out / name}", flush=True)
    size = "--quick" if args.quick else "--full" if args.full else "default"
    page = write_results_page(args.out, names, seconds, failures, size)
    print(f"results page: {page}", flush=True)
    if failures:
        print(f"failed: {', '.join(failures)}", file=sys.stderr)
        return 1
    return 0


# A Markdown link or image target: ](target) with no scheme, no leading / or #.
_RELATIVE_LINK = re.compile(r"(\]\()(?![a-zA-Z][a-zA-Z0-9+.-]*:|/|#)([^)\s]+)(\))")


def write_results_page(root: pathlib.Path, names, seconds: dict, failures, size: str) -> pathlib.Path:
    """Assemble `root/README.md` from each study's `summary.md`, links rewritten to be relative to `root`."""
    lines = [
        "# Results",
        "",
        f"Written by `python -m experiments` ({size} size). Each section is a study's `summary.md`, with its "
        "figures and tables; every number comes from the files beside it in the study's folder.",
        "",
        "| study | seconds | folder |",
        "| --- | --- | --- |",
    ]
    for name in names:
        took = f"{seconds[name]:.0f}" if name in seconds else "failed"
        lines.append(f"| {name} | {took} | [{name}/]({name}/) |")
    sections = []
    for name in names:
        summary = root / name / "summary.md"
        if name in failures or not summary.is_file():
            sections.append(f"## {name}\n\nThis study failed or wrote no summary.md; see the run's log.")
            continue
        prefix = pathlib.PurePosixPath(*pathlib.Path(os.path.relpath(summary.parent, root)).parts)
        text = _RELATIVE_LINK.sub(
            lambda m, prefix=prefix: f"{m[1]}{prefix / m[2]}{m[3]}", summary.read_text()
        )
        sections.append(text.strip())
    page = root / "README.md"
    page.write_text("\n".join(lines) + "\n\n" + "\n\n".join(sections) + "\n")
    return page


if __name__ == "__main__":
    sys.exit(main())
