"""Timing helpers shared by the benchmark scripts."""

import time
from collections.abc import Callable

import jax


def best_time(fn: Callable[[], object], *, repeats: int = 5, min_seconds: float = 0.0) -> float:
    """Best wall time of `fn()` after one warm-up run (compilation), in seconds: over `repeats` runs, and more
    until the runs have taken `min_seconds` (so that a millisecond kernel and a slow reference are both taken
    at their best over a comparable span of a shared machine's drifting speed)."""
    jax.block_until_ready(fn())
    best, spent, runs = float("inf"), 0.0, 0
    while runs < repeats or spent < min_seconds:
        start = time.perf_counter()
        jax.block_until_ready(fn())
        seconds = time.perf_counter() - start
        best, spent, runs = min(best, seconds), spent + seconds, runs + 1
    return best


def interleaved_best(
    fns: dict[str, Callable[[], object]], *, seconds: float = 2.0, burst: float = 0.02
) -> dict[str, float]:
    """Best wall time of each `fn()` (after a warm-up call each), taken in turns until `seconds` have passed:
    every function sees the same phases of a shared machine's drifting speed, so the ratios of the best times
    do not depend on which ran in a fast phase. In each turn each function runs for `burst` seconds (at least
    once), so that what follows a slow Python reference is timed warm, not only just after it flushed the
    caches."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    best = dict.fromkeys(fns, float("inf"))
    stop = time.perf_counter() + seconds
    while time.perf_counter() < stop:
        for name, fn in fns.items():
            turn_end = time.perf_counter() + burst
            while True:
                start = time.perf_counter()
                jax.block_until_ready(fn())
                end = time.perf_counter()
                best[name] = min(best[name], end - start)
                if end >= turn_end:
                    break
    return best


def timed(fn: Callable[[], object], *, repeats: int = 5) -> tuple[float, float, float]:
    """`(first, best, worst)` wall times of `fn()` in seconds: the first call (compilation included) and the
    best and worst of `repeats` further calls. `first - best` is about the compile time."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return first, min(times), max(times)


def print_table(rows: list[tuple[str, float]], *, reference: str) -> None:
    """Print `name  seconds  ratio-to-reference` for each row; `reference` names the naive row."""
    ref = dict(rows)[reference]
    width = max(len(name) for name, _ in rows)
    print(f"{'what':<{width}}  {'seconds':>12}  {'speed-up vs ' + reference:>24}")
    for name, seconds in rows:
        print(f"{name:<{width}}  {seconds:12.6f}  {ref / seconds:24.1f}x")
