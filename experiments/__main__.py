"""Run every experiment: `python -m experiments [--quick | --full] [--out DIR] [--data DIR] [--only NAME ...]
[--jobs N]`.

Each study runs in its own process (`python -m experiments.NAME`), `--jobs` of them at a time, the longest
first; its output goes to `OUT/NAME/log.txt`, and it writes its figures, tables and a `summary.md` into
`OUT/NAME/`. The run ends by assembling the summaries of the studies it ran, in `EXPERIMENTS` order, into one
page, `OUT/README.md`.

Why processes: most of a default study's time is tracing and compiling, which use one core each, so two
studies side by side on two cores take little more than the longer of the two; and each study's memory is
returned when it ends. Each running study is held to its own share of the cores (on Linux): XLA's CPU thread
pool takes every core it sees, and two such pools on the same cores slowed the solver loops of `conic_noise`
4–7× (each of many small parallel operations waits for a descheduled thread).
"""

import argparse
import os
import pathlib
import re
import subprocess
import sys
import time

from experiments import EXPERIMENTS, LONGEST_FIRST
from experiments._common import RESULTS_ROOT, progress

LOG_NAME = "log.txt"
LOG_TAIL_LINES = 20  # of a failed study's log, printed with its failure


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _core_shares(jobs: int) -> list[set[int] | None]:
    """One disjoint set of the available cores per job slot (`None`, no pinning, where that is impossible)."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return [None] * jobs
    if jobs == 1 or len(cores) < jobs:
        return [None] * jobs
    return [set(cores[slot::jobs]) for slot in range(jobs)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    p.add_argument("--out", type=pathlib.Path, default=RESULTS_ROOT, help="results root (default: results/)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="reduced runs, for smoke tests")
    size.add_argument("--full", action="store_true", help="every study at its paper-grade size (slower)")
    p.add_argument("--data", type=pathlib.Path, default=None, help="motion-capture folder")
    p.add_argument("--only", nargs="+", choices=EXPERIMENTS, default=None, help="run only these")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="studies run at the same time (default: the cores available, at most 2 per study's needs)",
    )
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    args = p.parse_args(argv)
    if args.list:
        print("\n".join(EXPERIMENTS))
        return 0
    jobs = args.jobs if args.jobs is not None else max(1, min(2, _available_cores()))
    if jobs < 1:
        p.error(f"--jobs must be at least 1, got {args.jobs}")
    names = [n for n in EXPERIMENTS if n in (args.only or EXPERIMENTS)]
    seconds, failures = _run_all(names, args, jobs)
    size = "--quick" if args.quick else "--full" if args.full else "default"
    page = write_results_page(args.out, names, seconds, failures, size)
    print(f"results page: {page}", flush=True)
    if failures:
        print(f"failed: {', '.join(failures)}", file=sys.stderr)
        return 1
    return 0


def _command(name: str, args) -> list[str]:
    command = [sys.executable, "-m", f"experiments.{name}", "--out", str(args.out / name)]
    command += ["--quick"] if args.quick else ["--full"] if args.full else []
    if args.data is not None:
        command += ["--data", str(args.data)]
    return command


def _run_all(names, args, jobs):
    """Run the studies, `jobs` at a time, longest first; the seconds each took and the names that failed."""
    pending = sorted(names, key=LONGEST_FIRST.index)
    free_shares = _core_shares(jobs)
    running, seconds, failures = {}, {}, []
    bar = progress(range(len(names)), desc="experiments")
    bar_iter = iter(bar)
    # Study processes run with the same working directory and a path that finds this checkout's packages first.
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(_ROOT), os.environ.get("PYTHONPATH")]))
    )
    while pending or running:
        while pending and len(running) < jobs:
            name = pending.pop(0)
            (args.out / name).mkdir(parents=True, exist_ok=True)
            log = open(args.out / name / LOG_NAME, "w")
            print(f"== {name} (log: {args.out / name / LOG_NAME})", flush=True)
            share = free_shares.pop()
            process = subprocess.Popen(_command(name, args), stdout=log, stderr=subprocess.STDOUT, env=env)
            if share is not None:
                # set from here, not by `preexec_fn` (a fork of this multithreaded process): the child is
                # still importing, and XLA's threads, started later, inherit the mask
                os.sched_setaffinity(process.pid, share)
            running[name] = (process, log, time.perf_counter(), share)
        time.sleep(0.2)
        for name, (process, log, started, share) in list(running.items()):
            if process.poll() is None:
                continue
            log.close()
            del running[name]
            free_shares.append(share)
            next(bar_iter, None)
            took = time.perf_counter() - started
            if process.returncode == 0:
                seconds[name] = took
                print(f"   {name} done in {took:.1f} s -> {args.out / name}", flush=True)
                continue
            failures.append(name)
            tail = (args.out / name / LOG_NAME).read_text().splitlines()[-LOG_TAIL_LINES:]
            print(
                f"!! {name} failed (exit {process.returncode}) after {took:.1f} s; the end of its log:\n    "
                + "\n    ".join(tail),
                file=sys.stderr,
                flush=True,
            )
    bar.close()
    return seconds, failures


_ROOT = pathlib.Path(__file__).resolve().parent.parent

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
