"""Load, forward kinematics and momentum of every shared clip: the time of each stage.

`python -m benchmarks.motion_pipeline [--quick]`. First, clip by clip, the first call of each stage, which
includes any compilation that clip's length triggers (clips padded to an already compiled length cost
milliseconds). Then the stages over all clips after compilation, against a naive reference: a per-frame,
per-joint numpy loop for kinematics and momentum (timed on a sample of frames and extrapolated), as a
from-scratch implementation would do it.
"""

import argparse
import time

import jax
import numpy as np

import jaxmotion
from benchmarks._timing import best_time, print_table

# The rate the experiments resample to.
RESAMPLE_RATE = 30.0


def _log(r):
    """Rotation vector of a rotation matrix, numpy (angles well below π here)."""
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return 0.5 * skew if angle < 1e-8 else angle / (2 * np.sin(angle)) * skew


def naive_momentum(motion, body, frames):
    """Per-frame loops: FK joint by joint, then the momentum sum bone by bone (central differences)."""
    rotations = np.asarray(motion.rotations)
    local = np.asarray(motion.local_translations())
    parents = motion.skeleton.parents
    end = np.asarray(body.end)
    mass = np.asarray(body.mass)
    inertia = np.asarray(body.inertias())
    dt = 1.0 / motion.frame_rate

    def state(t):
        ori, pos = [None] * len(parents), [None] * len(parents)
        for k, p in enumerate(parents):
            ori[k] = rotations[t, k] if p < 0 else ori[p] @ rotations[t, k]
            pos[k] = local[t, k] if p < 0 else pos[p] + ori[p] @ local[t, k]
        return [(pos[j] + ori[j] @ (0.5 * end[b]), ori[j]) for b, j in enumerate(body.joints)]

    out = []
    for t in range(1, frames + 1):
        before, now, after = state(t - 1), state(t), state(t + 1)
        com = sum(m * c for m, (c, _) in zip(mass, now, strict=True)) / mass.sum()
        v = [(a[0] - b[0]) / (2 * dt) for a, b in zip(after, before, strict=True)]
        vc = sum(m * vi for m, vi in zip(mass, v, strict=True)) / mass.sum()
        big_l = np.zeros(3)
        for b, (c, r) in enumerate(now):
            w = _log(after[b][1] @ before[b][1].T) / (2 * dt)
            big_l += r @ inertia[b] @ r.T @ w + mass[b] * np.cross(c - com, v[b] - vc)
        out.append(big_l)
    return out


def _first_call(fn, *args, **kwargs):
    """`fn(*args, **kwargs)`, results ready, and its wall time: at a new clip length it includes compilation."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - start


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.motion_pipeline", description=__doc__)
    p.add_argument("--quick", action="store_true", help="a few clips only")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    root = jaxmotion.mocap_dir()
    paths = sorted((root / "cmu16").glob("*.amc*")) + sorted((root / "bandai-walk").glob("*.bvh*"))
    if args.quick:
        paths = paths[:2] + paths[-2:]
    stages = ("load", "forward_kinematics", "momentum", "momentum report", f"resample {RESAMPLE_RATE:g} fps")
    # Clip by clip, in order: the first call at a clip length pays for whatever compilation it triggers.
    print("first-call seconds per clip (compilation included):")
    print(f"{'clip':<26} {'frames':>6}" + "".join(f"  {name:>18}" for name in stages))
    motions, first = [], []
    for path in paths:
        motion, load_s = _first_call(jaxmotion.load, path)
        body = jaxmotion.body_model(motion.skeleton)
        row = [
            load_s,
            _first_call(jaxmotion.forward_kinematics, motion)[1],
            _first_call(jaxmotion.momentum, motion, body)[1],
            _first_call(jaxmotion.momentum, motion, body, scheme="report")[1],
            _first_call(jaxmotion.resample, motion, RESAMPLE_RATE)[1],
        ]
        print(f"{path.name:<26} {motion.num_frames:>6}" + "".join(f"  {s:18.2f}" for s in row), flush=True)
        motions.append(motion)
        first.append(row)
    first = np.array(first)
    frames = sum(m.num_frames for m in motions)
    print(
        f"{len(motions)} clips, {frames} frames; first calls in total: "
        + ", ".join(f"{name} {t:.1f} s" for name, t in zip(stages, first.sum(axis=0), strict=True))
        + f"; all {first.sum():.1f} s"
    )
    bodies = [jaxmotion.body_model(m.skeleton) for m in motions]

    def load():
        return [jaxmotion.load(path) for path in paths]

    def kinematics():
        return [jaxmotion.forward_kinematics(m) for m in motions]

    def physics():
        return [jaxmotion.momentum(m, b) for m, b in zip(motions, bodies, strict=True)]

    load_s = best_time(load, repeats=1)
    fk_s = best_time(kinematics, repeats=3)
    mom_s = best_time(physics, repeats=3)
    sample = 10
    naive_momentum(motions[0], bodies[0], 1)  # warm-up: the JAX-array conversions compile once
    start = time.perf_counter()
    naive_momentum(motions[0], bodies[0], sample)
    naive_s = (time.perf_counter() - start) / sample * frames
    print("after compilation, all clips:")
    print_table(
        [
            ("load (BVH + ASF/AMC parsing)", load_s),
            ("forward_kinematics", fk_s),
            ("momentum (includes kinematics)", mom_s),
            ("naive numpy loop momentum (extrapolated)", naive_s),
        ],
        reference="naive numpy loop momentum (extrapolated)",
    )


if __name__ == "__main__":
    main()
