"""Calibration of an off-axis ellipsoidal mirror's A, B, C from noisy pixels, against scipy's least_squares.

Both minimise the same reprojection error in pixels from the same start (A, B, C off by 5 %, 1 %, 1 %) on
the same data (one curve of scene points, 0.5 px Gaussian noise). The references use
`scipy.optimize.least_squares` (trust-region reflective, finite-difference Jacobian) with the forward
projection computed either

- naively, one `scipy.optimize.fsolve` per scene point per evaluation (the per-point solve of
  `benchmarks/forward_projection.py`), or
- by the jitted `jaxmirror.forward_project`, called once per evaluation from numpy.

    python -m benchmarks.calibration [--quick]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import jaxmirror as jm  # noqa: E402
from benchmarks._timing import best_time, print_table  # noqa: E402
from benchmarks.forward_projection import scipy_reference  # noqa: E402


def _numpy_pixels(camera, mirror_points):
    """Pixels of mirror points through the pinhole camera, in numpy."""
    d = (np.asarray(mirror_points) - np.asarray(camera.centre)) @ np.asarray(camera.rotation)
    metric = float(camera.focal_length) * d[:, :2] / d[:, 2:3]
    return metric / float(camera.pixel_pitch) + np.asarray(camera.principal_point)


def scipy_calibration(camera, observed, scene, init, project, grid: int):
    """`least_squares` on the pixel residuals; `project(abc)` gives the mirror points (n, 3)."""
    observed = np.asarray(observed)

    def residuals(abc):
        return (_numpy_pixels(camera, project(abc)) - observed).ravel()

    x0 = np.array([float(init.A), float(init.B), float(init.C)])
    return least_squares(residuals, x0, x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.calibration", description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer scene points")
    args = p.parse_args(argv)
    n = 40 if args.quick else 200
    grid = 16

    camera, mirror = jm.rigs.rig("ellipsoid", off_axis=True)
    scene = jax.vmap(jm.rigs.segment())(jnp.linspace(0.0, 1.0, n))
    clean = jax.vmap(camera.metric_to_pixel)(
        jm.forward_project(camera, mirror, scene, grid=grid).image_points
    )
    observed = clean + 0.5 * jax.random.normal(jax.random.key(0), clean.shape)
    init = jm.Conic(mirror.A * 1.05, mirror.B * 1.01, mirror.C * 0.99)

    run = lambda: jm.calibrate_conic(camera, observed, scene, init=init, grid=grid, throw=False)
    t_jax = best_time(run, repeats=3 if args.quick else 5)
    calibration = run()

    scene_np = np.asarray(scene)
    naive = lambda abc: scipy_reference(camera, jm.Conic(*abc), scene_np, grid)
    start = time.perf_counter()
    fit_naive = scipy_calibration(camera, observed, scene, init, naive, grid)
    t_naive = time.perf_counter() - start

    project = jax.jit(lambda abc: jm.forward_project(camera, jm.Conic(*abc), scene, grid=grid).mirror_points)
    jitted = lambda abc: np.asarray(project(jnp.asarray(abc)))
    jitted(np.asarray(calibration.parameters))  # compile
    start = time.perf_counter()
    fit_jitted = scipy_calibration(camera, observed, scene, init, jitted, grid)
    t_jitted = time.perf_counter() - start

    truth = np.array([float(mirror.A), float(mirror.B), float(mirror.C)])
    theta = np.asarray(calibration.parameters)
    print(f"{n} scene points on one curve, off-axis ellipsoid rig, 0.5 px noise; truth A, B, C = {truth}")
    print(
        f"jaxmirror: successful {bool(calibration.result == jm.FitResult.successful)}, {int(calibration.num_steps)} steps, rms residual "
        f"{float(calibration.rms_residual):.4f} px, relative error {np.abs(theta / truth - 1)}"
    )
    for label, fit in (("per-point fsolve", fit_naive), ("jitted forward_project", fit_jitted)):
        print(
            f"scipy ({label}): status {fit.status}, {fit.nfev} evaluations, max |Δθ/θ| vs jaxmirror "
            f"{np.max(np.abs(fit.x / theta - 1)):.1e}"
        )
    reference = "scipy least_squares, per-point fsolve"
    print_table(
        [
            (reference, t_naive),
            ("scipy least_squares, jitted forward_project", t_jitted),
            ("jaxmirror.calibrate_conic (jit)", t_jax),
        ],
        reference=reference,
    )


if __name__ == "__main__":
    main()
