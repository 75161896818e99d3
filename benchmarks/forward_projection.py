"""Forward projection of 10⁵ scene points through an off-axis ellipsoidal mirror, against per-point scipy.

The reference solves the same problem one point at a time, as one would without JAX: the same grid search
for a starting point (vectorised over the grid with numpy) and `scipy.optimize.fsolve` on the same residual.
It is timed on a sample of points (evenly spread over the set) and extrapolated linearly to all of them
(per-point cost times the number of points; the per-point solves are independent).

It also measures the machine's double-precision peak with a `jnp.dot` of two 1024 × 1024 matrices, and
counts the useful floating-point work of the method `forward_project` runs: the guess search's score per
point and grid ray, plus, per Newton step taken, one residual with its written-out 3 × 3 Jacobian, the 3 × 3
solve and the termination test (`FLOPS_PER_SCORE`, `FLOPS_PER_NEWTON_STEP`, counted from the kernel's
operations). It prints the time that work would take at the peak, and how far the projection is from it.

    python -m benchmarks.forward_projection [--quick]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import fsolve  # noqa: E402

import jaxmirror as jm  # noqa: E402
from benchmarks._timing import print_table, timed  # noqa: E402

# The guess search's score cos·|cos| = ⟨d, P − q⟩ |⟨d, P − q⟩| / ‖P − q‖² of a point P and a grid ray (q, d):
# 3 subtractions, 10 flops for the two dot products, a product and a division, and a comparison in the max.
FLOPS_PER_SCORE = 16
# One Newton step of one point, counted from the operations of forward_project's kernel: the residual (81
# flops: ∇F, F, four norms with their square roots and reciprocals), its Jacobian written out by the chain
# rule and the adjugate solve (314, the Hessian of a conic folded), the update and the termination test (20).
FLOPS_PER_NEWTON_STEP = 415


def scipy_reference(camera, mirror, scene_points, grid: int):
    """Per-point scipy solve of the conic mirror's reflection residual; returns the mirror points."""
    A, B, C = float(mirror.A), float(mirror.B), float(mirror.C)
    c = np.asarray(camera.centre)
    f = float(camera.focal_length)
    lo, hi = np.asarray(camera.image_corners())
    s = (np.arange(grid) + 0.5) / grid
    m1, m2 = np.meshgrid(lo[0] + (hi[0] - lo[0]) * s, lo[1] + (hi[1] - lo[1]) * s)
    rays = np.stack([m1.ravel(), m2.ravel(), np.full(m1.size, f)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)

    def F(x):
        return x[0] ** 2 + x[1] ** 2 + A * x[2] ** 2 + B * x[2] - C

    def grad(x):
        return np.array([2 * x[0], 2 * x[1], 2 * A * x[2] + B])

    # The grid of mirror points and reflected rays, as forward_project builds it (lower sheet, first hit).
    qa = rays[:, 0] ** 2 + rays[:, 1] ** 2 + A * rays[:, 2] ** 2
    qb = 2 * (rays[:, :2] @ c[:2] + A * c[2] * rays[:, 2]) + B * rays[:, 2]
    disc = qb**2 - 4 * qa * F(c)
    t = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa)
    points = c + t[:, None] * rays
    n = np.stack([grad(x) for x in points])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    reflected = rays - 2 * np.sum(n * rays, axis=1, keepdims=True) * n
    hit = (disc >= 0) & (t > 0)

    def residual(x, P):
        g = grad(x)
        nx = g / np.linalg.norm(g)
        h = (P - x) / np.linalg.norm(P - x) + (c - x) / np.linalg.norm(c - x)
        h /= np.linalg.norm(h)
        return nx - (nx @ h) * h + F(x) / (np.linalg.norm(g) * np.linalg.norm(x - c)) * h

    out = []
    for P in scene_points:
        to_scene = P - points
        cosine = np.where(
            hit, np.sum(to_scene * reflected, axis=1) / np.linalg.norm(to_scene, axis=1), -np.inf
        )
        x0 = points[np.argmax(cosine)]
        out.append(fsolve(residual, x0, args=(P,), xtol=1e-12))
    return np.array(out)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.forward_projection", description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer points, smaller scipy sample")
    args = p.parse_args(argv)
    n, sample = (10_000, 50) if args.quick else (100_000, 300)
    grid = 16

    camera, mirror = jm.rigs.rig("ellipsoid", off_axis=True)
    rng = np.random.default_rng(0)
    # Scene points around the rig, where the mirror shows them (beside and below it).
    scene = rng.uniform((0.07, -0.12, -0.10), (0.20, 0.12, 0.03), size=(n, 3))
    scene_j = jnp.asarray(scene)

    run = lambda: jm.forward_project(camera, mirror, scene_j, grid=grid)
    first, t_jax, t_worst = timed(run, repeats=3 if args.quick else 5)
    projection = run()

    # Every `step`-th point, so that the sample spans the set.
    step = n // sample
    start = time.perf_counter()
    reference = scipy_reference(camera, mirror, scene[::step][:sample], grid)
    t_scipy = (time.perf_counter() - start) / sample * n

    ok = np.asarray(projection.ok)
    diff = np.abs(reference - np.asarray(projection.mirror_points[::step][:sample]))[
        ok[::step][:sample]
    ].max()
    print(
        f"{n} scene points, off-axis ellipsoid rig; {ok.sum()} found, Newton steps mean "
        f"{float(projection.steps.mean()):.2f} max {int(projection.steps.max())}; jax vs scipy mirror points "
        f"agree to {diff:.1e} m on the sample"
    )
    print(f"scipy: {sample} points timed (every {step}th), extrapolated to {n}")
    print(
        f"forward_project: first call {first:.2f} s (compilation {first - t_jax:.2f} s), runs {t_jax:.3f}-{t_worst:.3f} s"
    )
    print_table(
        [(f"scipy fsolve per point (x{n})", t_scipy), ("jaxmirror.forward_project (jit, vmap)", t_jax)],
        reference=f"scipy fsolve per point (x{n})",
    )

    # The machine's peak, and the useful work.
    a = jnp.asarray(rng.normal(size=(1024, 1024)))
    dot = jax.jit(jnp.dot)
    _, t_dot, _ = timed(lambda: dot(a, a), repeats=5)
    peak = 2 * 1024**3 / t_dot
    guess = n * grid * grid * FLOPS_PER_SCORE
    flops = guess + float(projection.steps.sum()) * FLOPS_PER_NEWTON_STEP
    at_peak = flops / peak
    print(
        f"\npeak (jnp.dot 1024x1024 f64): {peak / 1e9:.1f} GFLOP/s; useful work {flops / 1e9:.2f} GFLOP "
        f"(guess search {guess / 1e9:.2f}, {FLOPS_PER_NEWTON_STEP} flops per Newton step and point); at peak "
        f"{at_peak * 1e3:.1f} ms; forward_project {t_jax * 1e3:.0f} ms = {t_jax / at_peak:.1f}x the time at peak "
        f"({flops / t_jax / 1e9:.2f} GFLOP/s)"
    )
    # Issue #19's targets for 10⁵ points.
    speedup = t_scipy / t_jax
    print(
        f"targets: >= 1000x scipy: {speedup:.0f}x ({'met' if speedup >= 1000 else 'missed'}); within 20x of the "
        f"time at peak: {t_jax / at_peak:.1f}x ({'met' if t_jax / at_peak <= 20 else 'missed'})"
    )


if __name__ == "__main__":
    main()
