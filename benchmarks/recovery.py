"""Mirror-point recovery along an image curve: RK4 in JAX against scipy's `solve_ivp` on the same ODE.

`python -m benchmarks.recovery [--quick]`. One side of the rig's square seen in the off-axis ellipsoid
(`jaxmirror.rigs`), sampled at 1000 image points with the exact flow. The toolkit integrates the corrected
(specular) system and its scalar depth form with fixed-step RK4 (`recover_curve`, jitted; timed after
compilation, with diagnostics off and on). The reference is scipy's adaptive RK45 (`rtol=1e-10`) on the same 6×3
least-squares ODE written in numpy, with the sampled data read by scipy cubic splines, output at the same τ.
Then 1000 curves at once with `vmap` against the per-curve JAX loop and the per-curve scipy time: curves that
share one image curve (the scene points and starts differ: what is computed from the image data is computed
once for all), and curves with image points of their own.
"""

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.integrate
import scipy.interpolate

import jaxmirror as jm
from benchmarks._timing import best_time, interleaved_best, print_table, timed
from jaxmirror import rigs


def numpy_field(centre, focal, m_spline, flow_spline, scene_spline):
    """The corrected system (paper rows + tangency row, block-scaled) in numpy, for `solve_ivp`."""

    def field(t, x):
        m, m_dot, p = m_spline(t), flow_spline(t), scene_spline(t)
        v = np.array([m[0], m[1], focal])
        s = np.linalg.norm(v)
        ray = v / s
        v_dot = np.array([m_dot[0], m_dot[1], 0.0])
        ray_dot = (v_dot - ray * (ray @ v_dot)) / s
        speed2 = ray_dot @ ray_dot
        foot = centre - (centre @ ray) * ray
        foot_dot = -(centre @ ray_dot) * ray - (centre @ ray) * ray_dot
        to_p, to_c = p - x, centre - x
        normal = to_p / np.linalg.norm(to_p) + to_c / np.linalg.norm(to_c)
        normal /= np.linalg.norm(normal)
        speed = np.sqrt(speed2)
        rows = np.vstack(
            [np.outer(ray, ray_dot) / speed, [focal, 0.0, -m[0]], [0.0, focal, -m[1]], normal[None, :]]
        )
        rhs = np.concatenate(
            [
                (x - foot + ray * (foot_dot @ ray_dot) / speed2) * speed,
                [m_dot[0] * (x[2] - centre[2]), m_dot[1] * (x[2] - centre[2])],
                [0.0],
            ]
        )
        rows[3:5] /= np.linalg.norm(rows[3:5], axis=1, keepdims=True)
        rhs[3:5] /= np.linalg.norm([[focal, 0.0, -m[0]], [0.0, focal, -m[1]]], axis=1)
        return np.linalg.lstsq(rows, rhs, rcond=None)[0]

    return field


def scipy_recover(camera, taus, m, flow, scene, x0):
    taus = np.asarray(taus)
    splines = [scipy.interpolate.CubicSpline(taus, np.asarray(a), axis=0) for a in (m, flow, scene)]
    field = numpy_field(np.asarray(camera.centre), float(camera.focal_length), *splines)
    sol = scipy.integrate.solve_ivp(
        field, (taus[0], taus[-1]), np.asarray(x0), method="RK45", t_eval=taus, rtol=1e-10, atol=1e-14
    )
    return sol.y.T, sol.nfev


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.recovery", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    n = 200 if args.quick else 1000
    batch = 100 if args.quick else 1000
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    vertices = rigs.square().vertices
    taus = jnp.linspace(0.0, 1.0, n)
    side = eqx.filter_jit(jm.project_curve)(camera, mirror, jm.LineSegment(vertices[0], vertices[1]), taus)
    m, flow, scene, truth = side.image_points, side.image_flow, side.scene_points, side.mirror_points
    x0 = truth[0]

    def recover(method, scene, x0, diagnostics=False, image_points=m):
        out = jm.recover_curve(
            camera,
            taus,
            image_points,
            scene,
            x0,
            method=method,
            image_flow=flow,
            pixels=False,
            diagnostics=diagnostics,
        )
        return out.mirror_points if not diagnostics else (out.mirror_points, out.singular_values)

    one = {
        (method, diagnostics): eqx.filter_jit(lambda s, x, m=method, d=diagnostics: recover(m, s, x, d))
        for method in ("specular", "depth")
        for diagnostics in (False, True)
    }
    error = lambda x: float(
        np.max(np.linalg.norm(np.asarray(x) - truth, axis=1) / np.linalg.norm(truth, axis=1))
    )

    scipy_label = f"scipy solve_ivp RK45, 1 curve x {n}"
    calls = {scipy_label: lambda: scipy_recover(camera, taus, m, flow, scene, x0)[0]}
    compile_lines = []
    for (method, diagnostics), fn in one.items():
        label = f"jax RK4 {method}, diagnostics {'on' if diagnostics else 'off'}, 1 curve x {n}"
        start = time.perf_counter()
        jax.block_until_ready(fn(scene, x0))
        compile_lines.append(f"  {label}: compile+first {time.perf_counter() - start:.2f} s")
        calls[label] = lambda fn=fn: fn(scene, x0)
    # Taken in turn over the same seconds, so that the machine's drifting speed does not favour either side.
    best = interleaved_best(calls, seconds=1.0 if args.quick else 4.0)
    rows = list(best.items())
    scipy_seconds = best[scipy_label]
    scipy_points, nfev = scipy_recover(camera, taus, m, flow, scene, x0)
    print(
        f"one curve of {n} samples (max relative error: scipy {error(scipy_points):.1e} with {nfev} RHS calls,"
        f" specular {error(one['specular', False](scene, x0)):.1e}, depth {error(one['depth', False](scene, x0)):.1e})"
    )
    print("\n".join(compile_lines))
    print_table(rows, reference=scipy_label)

    # A batch: the scene points slid along their reflected rays (same mirror points), starts perturbed.
    scales = jnp.linspace(0.5, 2.0, batch)
    scenes = truth[None] + scales[:, None, None] * (scene - truth)[None]
    starts = x0[None] + 1e-4 * jnp.sin(jnp.arange(batch, dtype=float))[:, None] * x0[None]
    specular = one["specular", False]
    batched = eqx.filter_jit(jax.vmap(specular))
    sample = max(1, batch // 20)
    some = list(zip(scenes[:sample], starts[:sample], strict=True))
    loop_seconds = best_time(lambda: [specular(s, x) for s, x in some], repeats=2) * batch / sample
    first, vmap_best, vmap_worst = timed(lambda: batched(scenes, starts), repeats=10)
    # The same curves, each with image points of its own (moved by a hair): nothing computed from the image
    # data is shared, as in a batch of noisy trials.
    images = m[None] * (1.0 + 1e-9 * jnp.cos(jnp.arange(batch, dtype=float)))[:, None, None]
    own = eqx.filter_jit(jax.vmap(lambda i, s, x: recover("specular", s, x, image_points=i)))
    own_first, own_best, own_worst = timed(lambda: own(images, scenes, starts), repeats=10)
    rows = [
        (f"scipy solve_ivp, {batch} curves (extrapolated)", scipy_seconds * batch),
        (f"jax RK4 specular, loop of {batch} (extrapolated)", loop_seconds),
        (f"jax RK4 specular, vmap over {batch} (one image curve)", vmap_best),
        (f"jax RK4 specular, vmap over {batch} (image curves of their own)", own_best),
    ]
    print(
        f"\n{batch} curves of {n} samples (vmap, one image curve: compile+first {first:.2f} s, runs"
        f" {vmap_best:.3f}-{vmap_worst:.3f} s; image curves of their own: compile+first {own_first:.2f} s, runs"
        f" {own_best:.3f}-{own_worst:.3f} s)"
    )
    print_table(rows, reference=rows[0][0])


if __name__ == "__main__":
    main()
