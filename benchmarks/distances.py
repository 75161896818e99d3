"""All-pairs frame distances on the ten CMU walks: the point-cloud kernel against a per-pair numpy loop (the
report's framework, about 150 hours) and against one `jnp.dot` of the frames' coordinates (the floor).

    python -m benchmarks.distances [--quick] [--huge] [--data DIR]

The ten clips are concatenated (4246 frames at 120 fps, window 40; every 4th frame for 30 fps, window 10) and
compared with themselves in one call, as `jaxmotion.transition_database` does; windows that straddle two clips
are computed and ignored. `--huge` also fills the transition candidates of a 10⁵-frame database (the clips
repeated) in bounded memory and reports the peak resident memory; it takes minutes on a laptop CPU.
"""

import argparse
import functools
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxmotion
from benchmarks._timing import best_time, print_table

CLIPS = ("16_11", "16_12", "16_15", "16_16", "16_21", "16_31", "16_32", "16_33", "16_34", "16_58")


def per_pair(a: np.ndarray, b: np.ndarray, i: int, j: int, k: int) -> float:
    """Kovar's closed form for one pair of windows, as a per-pair implementation computes it."""
    p, q = a[i : i + k].reshape(-1, 3).astype(np.float64), b[j : j + k].reshape(-1, 3).astype(np.float64)
    w = np.full(len(p), 1 / len(p))
    xb, zb, xq, zq = w @ p[:, 0], w @ p[:, 2], w @ q[:, 0], w @ q[:, 2]
    num = w @ (p[:, 0] * q[:, 2] - q[:, 0] * p[:, 2]) - (xb * zq - xq * zb)
    den = w @ (p[:, 0] * q[:, 0] + p[:, 2] * q[:, 2]) - (xb * xq + zb * zq)
    t = np.arctan2(num, den)
    c, s = np.cos(t), np.sin(t)
    x0, z0 = xb - xq * c - zq * s, zb + xq * s - zq * c
    moved = np.stack([c * q[:, 0] + s * q[:, 2] + x0, q[:, 1], -s * q[:, 0] + c * q[:, 2] + z0], 1)
    return float(w @ np.sum((p - moved) ** 2, axis=1))


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_walks(data, clips) -> list[np.ndarray]:
    folder = jaxmotion.mocap_dir(data) / "cmu16"
    positions = []
    for name in clips:
        pos, _ = jaxmotion.forward_kinematics(jaxmotion.load(next(folder.glob(f"{name}.amc*"))))
        positions.append(np.asarray(pos, np.float32))
    return positions


def run(
    frames: np.ndarray, window: int, label: str, *, pairs: int, repeats: int, loop_repeats: int, span: float
) -> None:
    n, joints = frames.shape[0], frames.shape[1]
    windows = n - window + 1
    print(
        f"\n{label}: {n} frames, {joints} joints, window {window}: {windows}² = {windows**2:.3g} window pairs"
    )
    rng = np.random.default_rng(0)
    sample = rng.integers(0, windows, size=(pairs, 2))

    def sample_loop():
        for i, j in sample:
            per_pair(frames, frames, i, j, window)

    # On a shared machine speed drifts by up to 1.7x over seconds: the loop and the kernels are each taken at
    # their best over at least `span` seconds of runs, after a warm-up run.
    per_pair_seconds = best_time(sample_loop, repeats=loop_repeats, min_seconds=span) / pairs
    timed = functools.partial(best_time, repeats=repeats, min_seconds=span)
    loop = per_pair_seconds * windows**2

    flat = jnp.asarray(frames.reshape(n, 3 * joints))
    floor = jax.jit(lambda x: jnp.dot(x, x.T))
    a = jnp.asarray(frames)
    momenta = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    kernels = {
        "jnp.dot floor (N x 3J)(3J x N)": lambda: floor(flat),
        "point_cloud_distance": lambda: jaxmotion.point_cloud_distance(a, window=window),
        "point_cloud_distance + alignment": lambda: jaxmotion.point_cloud_distance(
            a, window=window, return_alignment=True
        ),
        "point_cloud_candidates (8 per row)": lambda: jaxmotion.point_cloud_candidates(
            a, window=window, exclude=window
        ),
        "momentum_distance (raw, N x N)": lambda: jaxmotion.momentum_distance(
            jaxmotion.Momentum(linear=momenta, angular=momenta),
            jaxmotion.Momentum(linear=momenta, angular=momenta),
        ),
    }
    rows = [(f"numpy per-pair loop ({pairs} pairs, extrapolated)", loop)]
    rows += [(name, timed(fn)) for name, fn in kernels.items()]
    print_table(rows, reference=rows[0][0])
    times = dict(rows)
    speedup, over_floor = (
        loop / times["point_cloud_distance"],
        times["point_cloud_distance"] / times[rows[1][0]],
    )
    print(f"per-pair loop: {per_pair_seconds * 1e6:.1f} µs a pair")
    # The targets are set for the ten walks; --quick's two clips are too small for them.
    verdict = lambda met: (" met" if met else " NOT met") if span else " not judged with --quick"
    print(
        f"point_cloud_distance: {speedup:.3g}x the per-pair loop (target 1e4:{verdict(speedup >= 1e4)}), "
        f"{over_floor:.2f}x the floor (target <= 5:{verdict(over_floor <= 5)})"
    )
    d = np.asarray(jaxmotion.point_cloud_distance(a, window=window))
    checks = [per_pair(frames, frames, i, j, window) for i, j in sample[:200]]
    error = np.max(np.abs(d[sample[:200, 0], sample[:200, 1]] - checks))
    print(
        f"float32 kernel vs float64 per-pair loop on 200 pairs: max |error| {error:.2e} m², median D {np.median(d):.4f} m²"
    )
    print(f"peak resident memory so far: {peak_rss_mib():.0f} MiB")


def huge(frames: np.ndarray, window: int, total: int) -> None:
    reps = -(-total // frames.shape[0])
    database = jnp.asarray(np.concatenate([frames] * reps)[:total])
    windows = total - window + 1
    print(f"\n10^5-frame database: {total} frames (the walks repeated {reps} times), window {window}")
    print(
        f"a dense float32 matrix would need {windows**2 * 4 / 2**30:.1f} GiB; peak RSS before: {peak_rss_mib():.0f} MiB"
    )
    start = time.perf_counter()
    found = jaxmotion.point_cloud_candidates(database, window=window, per_row=8, exclude=window, tile=1024)
    jax.block_until_ready(found)
    seconds = time.perf_counter() - start
    kept = int(jnp.sum(found.index >= 0))
    print(
        f"point_cloud_candidates: {seconds:.1f} s including compilation, {windows**2 / seconds:.3g} pairs/s"
    )
    print(f"candidates kept: {kept} ({kept / windows:.2f} per row); peak RSS after: {peak_rss_mib():.0f} MiB")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.distances", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two clips, fewer repeats")
    p.add_argument("--huge", action="store_true", help="also the 10^5-frame candidates run (minutes)")
    p.add_argument(
        "--data",
        default=None,
        help="motion-capture folder (default: $JAXMOTION_MOCAP or the sample data in jaxmotion/data)",
    )
    args = p.parse_args(argv)
    clips = CLIPS[:2] if args.quick else CLIPS
    walks = load_walks(args.data, clips)
    frames = np.concatenate(walks)
    pairs, repeats, loop_repeats, span = (300, 2, 2, 0.0) if args.quick else (1000, 10, 7, 0.5)
    settings = dict(pairs=pairs, repeats=repeats, loop_repeats=loop_repeats, span=span)
    run(frames, 40, "120 fps", **settings)
    run(np.concatenate([w[::4] for w in walks]), 10, "30 fps (every 4th frame)", **settings)
    if args.huge:
        huge(frames, 40, 100_000)


if __name__ == "__main__":
    main()
