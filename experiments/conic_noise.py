"""Noise study of the conic mirror from scene points: the paper's 3-point system, the n-point least squares
(`conic_from_points`) and the calibration by gradient (`calibrate_conic`, started from the least squares),
against the Cramér–Rao bound of the reprojection problem.

Rigs: `jaxmirror.rigs` ellipsoid and hyperboloid, camera on and off the axis (8 mm lens, 10 µm pixels).
Scene: n points along one curve (the rig's line segment), or K curves spread around and over the mirror (the
segment turned about the axis by 2πk/K and raised by 0, 6, 4 or 2 cm in turn). Pixel noise: Gaussian, σ in
pixels.

Per configuration and method, over trials: the spread (standard deviation) of A, B, C relative to their true
values, and the surface error, the largest height difference between estimated and true mirror over the
radii the scene points' reflections cover (µm), with the share of trials per solver outcome. The 3-point
system uses 3 points of the curve (first, middle, last) and only runs in the n = 3 rows: it is singular (C
does not enter it), so its C is whatever the start gave. Above 10 points the least squares is started from
its own fit (4 starts) to 10 of the points, then refined on all of them (at most 64 steps); the calibration
starts from the least squares (at most 128 steps). Noise-free cells report one trial (all are the same); the
200-point cells other than the goal's off the axis run `LARGE_TRIALS`, the others `TRIALS` (`summary.json` has
the counts).

The goal, part one: the calibration's spread beside the bound for one curve of 200 points at 0.5 px
(`efficiency.csv`). Part two: the bound for K = 1 … 32 curves, and the points per curve at which A, B, C have
a standard deviation below 0.5 % and the surface height one below 1 µm (`bound_sweep.csv`); the smallest
configuration that meets both for every rig is then checked with calibration trials (`verification.csv`).
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxmirror as jm
from experiments._common import (
    markdown_table,
    parse,
    parser,
    progress,
    savefig,
    script,
    write_csv,
    write_json,
    write_summary,
)
from jaxmirror import rigs

NAME = "conic_noise"
NOISE_PX = (0.0, 0.25, 0.5, 1.0, 2.0)
MIRRORS = ("ellipsoid", "hyperboloid")
METHODS = ("three_point", "least_squares", "calibration")
GOAL_SIGMA = 0.5
GOAL_LAYOUT = (1, 200)
TRIALS = 50  # --full: the paper-grade run
# The default run: fewer trials, three noise levels, two scene sizes (3 and 200 points: each size is a
# compilation of the solvers, about 30 s), a sweep over 1, 4 and 16 curves, no verification at 10⁴–10⁵
# points. The goal cell's ratio to the bound then has a 95 % half-width of about ±0.4 instead of ±0.2.
DEFAULT_TRIALS, DEFAULT_LARGE_TRIALS = 12, 3
DEFAULT_NOISE_PX = (0.0, 0.5, 2.0)
# Trials of the 200-point cells other than the goal's (kept at 5 since their least squares, a dense SVD of an
# 800 × 203 Jacobian per step before its steps went through the Jacobian's block-arrow structure, dominated the
# run time on 2 CPU cores: the published spreads are of these counts).
LARGE_TRIALS = 5
LARGE = 200
SUBSET = 10  # points of the least squares' first fit
STARTS = 4  # of the least squares' first fit
REFINE_STEPS = 64  # of the least squares on all the points (on the axis a single curve never converges)
# of the calibration: on the axis one curve leaves a flat valley that it would walk for hundreds of steps
CALIBRATION_STEPS = 128
CHUNK = 25  # points per Fisher-information chunk: one compilation serves every scene size of the sweep
BATCH = 40  # chunks per call (a partial last batch is padded: one compilation for every scene size)
RADII = 32
SWEEP_CURVES = (1, 2, 4, 8, 16, 32)  # --full; the default run sweeps DEFAULT_SWEEP_CURVES
DEFAULT_SWEEP_CURVES = (1, 4, 16)
SWEEP_POINTS = 100  # per curve, from which the points needed follow by the 1/√n law (then checked)
MAX_POINTS_PER_CURVE = 25_000  # beyond this the sweep only extrapolates
VERIFY_TRIALS = {"abc": 20, "both": 5}  # calibration trials at each goal's configuration (10⁴, 10⁵ points)
GOAL_SD_PCT, GOAL_HEIGHT_UM = 0.5, 1.0


def _curves(count: int, points_per_curve: int) -> jnp.ndarray:
    """Scene points on `count` copies of the rig's segment, turned about the axis and raised, shape (n, 3)."""
    segment = rigs.segment()
    a, b = np.asarray(segment.start), np.asarray(segment.end)
    taus = jnp.linspace(0.0, 1.0, points_per_curve)
    out = []
    for k in range(count):
        phi = 2 * np.pi * k / count
        turn = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
        lift = np.array([0.0, 0.0, 0.06 * ((k * 3) % 4) / 3 if count > 1 else 0.0])
        out.append(jax.vmap(jm.LineSegment(turn @ a + lift, turn @ b + lift))(taus))
    return jnp.concatenate(out)


def _abc(conic):
    return jnp.stack([conic.A, conic.B, conic.C])


def _outcome(estimate, mirror, radii):
    result = estimate.result
    return (
        _abc(estimate.conic),
        jm.surface_error(estimate.conic, mirror, radii),
        jm.sheet_height(estimate.conic, radii) - jm.sheet_height(mirror, radii),
        result == jm.FitResult.successful,
        result == jm.FitResult.nonlinear_max_steps_reached,
        result == jm.FitResult.poorly_determined,
    )


def _subset_fit(camera, mirror, scene, noisy):
    """The least squares from `STARTS` starts on `SUBSET` of the points spread along the scene (all if fewer)."""
    sub = np.linspace(0, scene.shape[0] - 1, min(SUBSET, scene.shape[0])).round().astype(int)
    return jm.conic_from_points(
        camera, noisy[sub], scene[sub], opening=mirror.opening, starts=STARTS, throw=False
    )


def _least_squares(camera, mirror, scene, noisy):
    first = _subset_fit(camera, mirror, scene, noisy)
    if scene.shape[0] <= SUBSET:
        return first
    return jm.conic_from_points(
        camera, noisy, scene, init=first.conic, starts=0, max_steps=REFINE_STEPS, throw=False
    )


def _calibrate(camera, scene, noisy, init):
    return jm.calibrate_conic(camera, noisy, scene, init=init, max_steps=CALIBRATION_STEPS, throw=False)


def _outcomes(mirror, radii, estimates):
    return {name: _outcome(e, mirror, radii) for name, e in estimates.items()}


@eqx.filter_jit
def _single(camera, mirror, scene, clean, radii, noise, sigma):
    """Every method on one trial."""
    noisy = clean + sigma * noise
    fit = _least_squares(camera, mirror, scene, noisy)
    estimates = {"least_squares": fit, "calibration": _calibrate(camera, scene, noisy, fit.conic)}
    return _outcomes(mirror, radii, estimates)


@eqx.filter_jit
def _batched(camera, mirror, scene, clean, radii, noise, sigma):
    """Every method on every trial: the least squares vmapped, the calibrations one after another (vmapped,
    `forward_project`'s conditional fallback would run for every trial at every step)."""
    noisy = clean[None] + sigma * noise
    fits = jax.vmap(lambda p: _least_squares(camera, mirror, scene, p))(noisy)
    calibrations = jax.lax.map(lambda a: _calibrate(camera, scene, *a), (noisy, fits.conic))
    estimates = {"least_squares": fits, "calibration": calibrations}
    if scene.shape[0] == 3:
        estimates["three_point"] = jax.vmap(
            lambda p: jm.conic_from_three_points(camera, p, scene, opening=mirror.opening)
        )(noisy)
    return jax.vmap(lambda e: _outcomes(mirror, radii, e))(estimates)


# Camera and mirror are traced, so each scene size compiles once for all four rigs. 200-point scenes run one
# trial at a time (a vmapped solve runs every trial for as many steps as the slowest), from a Python loop so
# that any trial count shares the compilation.
def _run_trials(camera, mirror, scene, clean, radii, noise, sigma):
    if scene.shape[0] < LARGE:
        out = _batched(camera, mirror, scene, clean, radii, noise, sigma)
        return jax.tree.map(np.asarray, out)
    outs = [_single(camera, mirror, scene, clean, radii, z, sigma) for z in noise]
    return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *outs)


def _chunk_information(camera, mirror, chunk):
    """JᵀJ of one chunk of scene points (unit noise), from the chunk's Cramér–Rao bound, and the radii its
    reflections span."""
    rho = jnp.linalg.norm(jm.forward_project(camera, mirror, chunk).mirror_points[:, :2], axis=1)
    return jnp.linalg.inv(jm.cramer_rao_bound(camera, mirror, chunk, 1.0)), jnp.min(rho), jnp.max(rho)


@eqx.filter_jit
def _batch_information(camera, mirror, chunks, weights):
    """`_chunk_information` summed over a batch of `BATCH` chunks, each weighted by `weights` (1, or 0 for
    the padding of a last, partial batch), one after another (vmapped, `forward_project`'s conditional
    fallback would always run). Every call has the same shapes, so the sweep compiles it once."""
    information, lo, hi = jax.lax.map(lambda c: _chunk_information(camera, mirror, c), chunks)
    used = weights > 0
    return (
        jnp.einsum("b,bpq->pq", weights, information),
        jnp.min(jnp.where(used, lo, jnp.inf)),
        jnp.max(jnp.where(used, hi, -jnp.inf)),
    )


@eqx.filter_jit
def _height_jacobian(mirror, radii):
    return jax.jacfwd(lambda abc: jm.sheet_height(jm.Conic(*abc, opening=mirror.opening), radii))(
        _abc(mirror)
    )


def _bound(camera, mirror, scene, sigma):
    """Relative standard deviations of A, B, C (%) and the largest height standard deviation (µm) from the
    bound; the information is summed over chunks of `CHUNK` points, so every scene size shares a compilation.
    """
    if scene.shape[0] % CHUNK:
        raise ValueError(f"scene size {scene.shape[0]} is not a multiple of {CHUNK}")
    # Each chunk takes every k-th point, so that it spans every curve: a chunk on one curve, seen from the
    # axis, has a nearly singular J, and inverting its bound back into information would lose digits.
    chunks = np.asarray(scene).reshape(CHUNK, -1, 3).transpose(1, 0, 2)
    # The last batch is padded with copies of the last chunk, of weight 0.
    count = len(chunks)
    padded = np.concatenate([chunks, np.repeat(chunks[-1:], -count % BATCH, axis=0)])
    weights = (np.arange(len(padded)) < count).astype(float)
    parts = [
        _batch_information(camera, mirror, padded[i : i + BATCH], weights[i : i + BATCH])
        for i in range(0, len(padded), BATCH)
    ]
    covariance = sigma**2 * np.linalg.inv(np.asarray(sum(p[0] for p in parts)))
    radii = jnp.linspace(min(p[1] for p in parts), max(p[2] for p in parts), RADII)
    g = np.asarray(_height_jacobian(mirror, radii))
    height_sd = np.sqrt(np.einsum("kp,pq,kq->k", g, covariance, g))
    sd_pct = 100 * np.sqrt(np.diag(covariance)) / np.abs(np.asarray(_abc(mirror)))
    return sd_pct, 1e6 * float(height_sd.max())


def _meets(sd_pct, height_um, goal):
    return bool(np.max(sd_pct) < GOAL_SD_PCT and (goal == "abc" or height_um < GOAL_HEIGHT_UM))


def _summary(values, truth, errors, heights, ok, max_steps, poorly):
    relative = (values - truth) / np.abs(truth)
    finite = np.all(np.isfinite(heights), axis=0)
    height_sd = np.where(finite, np.std(np.where(np.isfinite(heights), heights, 0.0), axis=0), np.inf)
    return {
        "sd_A_pct": 100 * np.std(relative[:, 0]),
        "sd_B_pct": 100 * np.std(relative[:, 1]),
        "sd_C_pct": 100 * np.std(relative[:, 2]),
        "bias_A_pct": 100 * np.mean(relative[:, 0]),
        "surface_median_um": 1e6 * np.median(errors),
        "surface_p90_um": 1e6 * np.quantile(errors, 0.9, method="higher"),  # no inf − inf
        "height_sd_um": 1e6 * float(np.max(height_sd)),  # the measured counterpart of the bound's
        "success_rate": float(np.mean(ok)),
        "max_steps_rate": float(np.mean(max_steps)),
        "poorly_determined_rate": float(np.mean(poorly)),
    }


def _label(name, off_axis):
    return {"mirror": name, "camera": "off-axis" if off_axis else "on-axis"}


def _clean_pixels(camera, mirror, scene):
    projection = jm.forward_project(camera, mirror, scene)
    if not bool(jnp.all(projection.ok)):
        raise RuntimeError(f"{mirror}: some of the {scene.shape[0]} scene points are not seen")
    rho = jnp.linalg.norm(projection.mirror_points[:, :2], axis=1)
    radii = jnp.linspace(jnp.min(rho), jnp.max(rho), RADII)
    return jax.vmap(camera.metric_to_pixel)(projection.image_points), radii


def _trial_count(layout, sigma, off_axis, trials, large_trials):
    if sigma == 0:
        return 1  # noise-free: every trial is the same
    if layout[0] * layout[1] < LARGE:
        return trials
    # On the axis one curve does not determine the conic (no method converges there): its goal cell shows
    # that with `large_trials`, and the trials go where the spread can be compared with the bound.
    if (layout, sigma) == (GOAL_LAYOUT, GOAL_SIGMA) and off_axis:
        return trials
    return large_trials


def _noise_study(layouts, noise, trials, large_trials, seed):
    rows = []
    cells = [(m, off, lay, s) for m in MIRRORS for off in (False, True) for lay in layouts for s in noise]
    key = jax.random.key(seed)
    for name, off_axis, (count, per_curve), sigma in progress(cells, "noise study"):
        camera, mirror = rigs.rig(name, off_axis=off_axis)
        scene = _curves(count, per_curve)
        clean, radii = _clean_pixels(camera, mirror, scene)
        count_here = _trial_count((count, per_curve), sigma, off_axis, trials, large_trials)
        key, sub = jax.random.split(key)
        # small scenes always run `trials` (one vmapped compilation); the σ = 0 rows report one of them
        runs = count_here if scene.shape[0] >= LARGE else trials
        noise_draws = jax.random.normal(sub, (runs, *clean.shape))
        started = time.perf_counter()
        out = _run_trials(camera, mirror, scene, clean, radii, noise_draws, jnp.asarray(sigma))
        seconds = time.perf_counter() - started
        truth = np.asarray(_abc(mirror))
        for method, fields in out.items():
            fields = [f[:count_here] for f in fields]
            rows.append(
                {
                    **_label(name, off_axis),
                    "curves": count,
                    "points": count * per_curve,
                    "sigma_px": sigma,
                    "method": method,
                    "trials": count_here,
                    **_summary(fields[0], truth, *fields[1:]),
                    "cell_seconds": seconds,
                }
            )
    return rows


def _beside_bound(bound_sd, measured):
    """Per parameter A, B, C: the bound's relative sd (%), the measured one (`measured["sd_A_pct"]` ...) and
    their ratio."""
    entry = {}
    for p, b in zip("ABC", bound_sd, strict=True):
        entry.update({f"bound_sd_{p}_pct": b, f"sd_{p}_pct": measured[f"sd_{p}_pct"]})
        entry[f"ratio_{p}"] = measured[f"sd_{p}_pct"] / b
    return entry


def _efficiency(rows):
    """Measured spread beside the bound, one curve of 200 points at 0.5 px, per rig and method."""
    table = []
    for name in MIRRORS:
        for off_axis in (False, True):
            camera, mirror = rigs.rig(name, off_axis=off_axis)
            label = _label(name, off_axis)
            bound_sd, bound_height = _bound(camera, mirror, _curves(*GOAL_LAYOUT), GOAL_SIGMA)
            for r in rows:
                if (r["mirror"], r["camera"], r["curves"], r["points"], r["sigma_px"]) != (
                    name,
                    label["camera"],
                    GOAL_LAYOUT[0],
                    GOAL_LAYOUT[0] * GOAL_LAYOUT[1],
                    GOAL_SIGMA,
                ) or r["method"] == "three_point":
                    continue
                entry = {**label, "method": r["method"], "trials": r["trials"], **_beside_bound(bound_sd, r)}
                # the sampling error of a standard deviation from N trials is about 1/√(2(N − 1))
                entry["ratio_95pct_halfwidth"] = 1.96 / np.sqrt(2 * max(r["trials"] - 1, 1))
                entry["bound_height_sd_um"] = bound_height
                entry["surface_median_um"] = r["surface_median_um"]
                entry["success_rate"] = r["success_rate"]
                entry["poorly_determined_rate"] = r["poorly_determined_rate"]
                entry["max_steps_rate"] = r["max_steps_rate"]
                table.append(entry)
    return table


def _points_needed(camera, mirror, count, goal, max_points):
    """The points per curve (a multiple of `CHUNK`) at which the bound meets `goal` ("abc": A, B, C below
    0.5 %; "both": and the height below 1 µm) with `count` curves: from the 1/√n law at `SWEEP_POINTS` per
    curve, then checked with the bound itself and raised by 2 % at a time until it meets the goal (`None`
    beyond `max_points` per curve, where it is only extrapolated)."""
    sd, height = _bound(camera, mirror, _curves(count, SWEEP_POINTS), GOAL_SIGMA)
    factor = np.max(sd) / GOAL_SD_PCT
    if goal == "both":
        factor = max(factor, height / GOAL_HEIGHT_UM)
    per_curve = int(np.ceil(SWEEP_POINTS * factor**2 / CHUNK)) * CHUNK
    entry = {"extrapolated": per_curve, "checked": None}
    for _ in range(8):
        if per_curve > max_points:
            break
        sd, height = _bound(camera, mirror, _curves(count, per_curve), GOAL_SIGMA)
        if _meets(sd, height, goal):
            entry.update(checked=per_curve, sd=sd, height=height)
            break
        per_curve = int(np.ceil(per_curve * 1.02 / CHUNK)) * CHUNK
    return entry


def _sweep(curve_counts, max_points):
    """The bound at `SWEEP_POINTS` per curve, and the points needed for each goal, per rig and curve count;
    with, per goal, the smallest configuration that meets it for every rig where it was checked."""
    rows = []
    for name in MIRRORS:
        for off_axis in (False, True):
            camera, mirror = rigs.rig(name, off_axis=off_axis)
            for count in progress(curve_counts, f"bound sweep {name}"):
                sd, height = _bound(camera, mirror, _curves(count, SWEEP_POINTS), GOAL_SIGMA)
                row = {**_label(name, off_axis), "curves": count}
                row.update({f"bound_sd_{p}_pct_at_{SWEEP_POINTS}": v for p, v in zip("ABC", sd, strict=True)})
                row[f"bound_height_sd_um_at_{SWEEP_POINTS}"] = height
                for goal in ("abc", "both"):
                    needed = _points_needed(camera, mirror, count, goal, max_points)
                    row[f"{goal}_extrapolated_points_per_curve"] = needed["extrapolated"]
                    row[f"{goal}_points_per_curve"] = needed["checked"]
                    row[f"{goal}_total_points"] = (
                        None if needed["checked"] is None else needed["checked"] * count
                    )
                rows.append(row)
    best = {}
    for goal in ("abc", "both"):
        for count in curve_counts:
            needed = [r[f"{goal}_points_per_curve"] for r in rows if r["curves"] == count]
            needed = [n for n in needed if n is not None]
            if not needed:
                continue
            config = (len(needed), -count * max(needed), count, max(needed))
            # the configuration that serves the most rigs, then the fewest points
            if goal not in best or config[:2] > best[goal][:2]:
                best[goal] = config
        if goal in best:
            best[goal] = best[goal][2:]
    return rows, best


def _verify_one(camera, mirror, scene, clean, radii, noise, sigma):
    noisy = clean + sigma * noise
    first = _subset_fit(camera, mirror, scene, noisy)
    return _outcome(jm.calibrate_conic(camera, noisy, scene, init=first.conic, throw=False), mirror, radii)


_verify = eqx.filter_jit(_verify_one)


def _verification(goal, layout, rows, trials, seed):
    """Calibration trials at a goal's configuration (for the rigs where the bound was checked there): the
    measured spread of A, B, C and of the heights beside the bound."""
    table = []
    scene = _curves(*layout)
    key = jax.random.key(seed + 1)
    for name in MIRRORS:
        for off_axis in (False, True):
            label = _label(name, off_axis)
            checked = [
                r
                for r in rows
                if (r["mirror"], r["camera"]) == (name, label["camera"])
                and r[f"{goal}_points_per_curve"] is not None
            ]
            if not checked:
                continue
            camera, mirror = rigs.rig(name, off_axis=off_axis)
            clean, radii = _clean_pixels(camera, mirror, scene)
            key, sub = jax.random.split(key)
            draws = jax.random.normal(sub, (trials, *clean.shape))
            outs = [
                _verify(camera, mirror, scene, clean, radii, z, jnp.asarray(GOAL_SIGMA))
                for z in progress(draws, f"verification {goal} {name}")
            ]
            fields = [np.stack([np.asarray(o[k]) for o in outs]) for k in range(len(outs[0]))]
            summary = _summary(fields[0], np.asarray(_abc(mirror)), *fields[1:])
            bound_sd, bound_height = _bound(camera, mirror, scene, GOAL_SIGMA)
            entry = {**label, "goal": goal, "curves": layout[0], "points": layout[0] * layout[1]}
            entry["trials"] = trials
            entry.update(_beside_bound(bound_sd, summary))
            entry["bound_height_sd_um"] = bound_height
            entry["height_sd_um"] = summary["height_sd_um"]
            entry["ratio_height"] = summary["height_sd_um"] / bound_height
            entry["surface_median_um"] = summary["surface_median_um"]
            entry["surface_p90_um"] = summary["surface_p90_um"]
            entry["success_rate"] = summary["success_rate"]
            table.append(entry)
    return table


def main(argv=None):
    p = parser(NAME, __doc__)
    p.add_argument(
        "--trials",
        type=int,
        default=None,
        help=f"trials per cell (default {DEFAULT_TRIALS}, {TRIALS} with --full, 4 with --quick)",
    )
    p.add_argument(
        "--large-trials",
        type=int,
        default=None,
        help=f"trials of the 200-point cells other than the goal's off the axis (default {DEFAULT_LARGE_TRIALS}, "
        f"{LARGE_TRIALS} with --full)",
    )
    args = parse(p, argv)
    quick, full = args.quick, args.full
    trials = args.trials or (4 if quick else TRIALS if full else DEFAULT_TRIALS)
    large_trials = min(args.large_trials or (LARGE_TRIALS if full else DEFAULT_LARGE_TRIALS), trials)
    noise = NOISE_PX if full else DEFAULT_NOISE_PX
    layouts = (
        [(1, 3)]
        if quick
        else [(1, 3), (1, 10), (1, 50), GOAL_LAYOUT, (4, 50)]
        if full
        else [(1, 3), GOAL_LAYOUT]
    )
    started = time.perf_counter()

    rows = _noise_study(layouts, noise, trials, large_trials, args.seed)
    write_csv(args.out / "conic_noise.csv", rows)
    efficiency = _efficiency(rows) if GOAL_LAYOUT in layouts else []
    if efficiency:
        write_csv(args.out / "efficiency.csv", efficiency)
    sweep_curves = (1, 4) if quick else SWEEP_CURVES if full else DEFAULT_SWEEP_CURVES
    sweep, best = _sweep(sweep_curves, 0 if quick else MAX_POINTS_PER_CURVE)
    write_csv(args.out / "bound_sweep.csv", sweep)
    verification = []
    if full:
        for goal, layout in best.items():
            verification += _verification(goal, layout, sweep, VERIFY_TRIALS[goal], args.seed)
    if verification:
        write_csv(args.out / "verification.csv", verification)
    _plot(rows, sweep, args.out)

    summary = {
        "trials_per_cell": {
            "default": trials,
            f"{LARGE}-point cells other than one curve at {GOAL_SIGMA} px off the axis": large_trials,
            "sigma 0 (noise-free, deterministic)": 1,
        },
        "efficiency_one_curve_200_points_0.5px": efficiency,
        "goal_configuration_at_0.5px": {
            {"abc": "A, B, C below 0.5 %", "both": "and the surface height below 1 um"}[goal]: {
                "curves": count,
                "points_per_curve": per_curve,
                "rigs": [
                    f"{r['mirror']}/{r['camera']}"
                    for r in sweep
                    if r["curves"] == count and r[f"{goal}_points_per_curve"]
                ],
            }
            for goal, (count, per_curve) in best.items()
        },
        "goal_verification": verification,
        "on_axis_note": (
            "With the camera on the axis one curve hardly constrains the conic (every reflection lies in its "
            "ray's meridional plane): the bound's sd of A is 100s of %, the least squares does not converge "
            f"in {REFINE_STEPS} steps, and the calibration either walks a few hundred steps along a flat "
            "valley to a minimum far from the truth or stops at max_steps; its result is then "
            "poorly_determined (sd from its own covariance above 50 %) or max_steps_reached, never success. "
            "Curves spread over the mirror remove this."
        ),
        "seconds": time.perf_counter() - started,
    }
    write_json(args.out / "summary.json", summary)
    _write_summary(args.out, summary, efficiency, verification, trials)
    for e in efficiency:
        print({k: (round(float(v), 4) if isinstance(v, float) else v) for k, v in e.items()})
    print("goal configurations (curves, points per curve):", best)
    for v in verification:
        print({k: (round(float(val), 4) if isinstance(val, float) else val) for k, val in v.items()})
    print(f"{time.perf_counter() - started:.1f} s")
    return summary


def _write_summary(out, summary, efficiency, verification, trials):
    columns = (
        "mirror",
        "camera",
        "method",
        "trials",
        "ratio_A",
        "ratio_B",
        "ratio_C",
        "ratio_95pct_halfwidth",
    )
    columns += ("success_rate", "poorly_determined_rate", "max_steps_rate")
    goals = "; ".join(
        f"{goal}: {summary_goal['curves']} curves × {summary_goal['points_per_curve']} points"
        for goal, summary_goal in summary["goal_configuration_at_0.5px"].items()
    )
    write_summary(
        out,
        "Conic mirror from scene points under pixel noise, beside the Cramér–Rao bound",
        [
            "The paper recovers the conic (A, B, C) from three scene points and their images by a 9×9 "
            "system; that system is singular (C does not enter it), so its C is whatever the start gave. "
            "The n-point least squares (`conic_from_points`) and the calibration by gradient "
            "(`calibrate_conic`) are compared with the Cramér–Rao bound of the reprojection problem, "
            f"{trials} trials per cell (`--full`: 50, five noise levels, five scene sizes "
            "and calibration trials at the goal configurations).",
            "### Efficiency: one curve of 200 points at 0.5 px\n\nThe spread of each estimate over the "
            "trials divided by the bound (1 is efficient; `ratio_95pct_halfwidth` is the sampling error of "
            "that ratio). The README's figures from the 50-trial run: the calibration's spread is 1.09× "
            "(ellipsoid) and 1.03× (hyperboloid) the bound off the axis, ± 0.2.\n\n"
            + markdown_table([{k: e[k] for k in columns if k in e} for e in efficiency]),
            "On the axis one curve hardly constrains the conic: the bound's sd of A is hundreds of percent and "
            "the calibration ends `poorly_determined` or at its step limit, never successful, as it should.",
            f"### How many points for A, B, C below 0.5 % (and the surface below 1 µm)\n\nFrom the bound "
            f"at 0.5 px, the smallest configuration for every rig: {goals}."
            + (
                " Calibration trials there: [verification.csv](verification.csv)."
                if verification
                else " (The calibration trials at those sizes run with `--full`.)"
            ),
            "![noise study](conic_noise.png) ![bound sweep](bound_sweep.png)",
            "Tables: [conic_noise.csv](conic_noise.csv), [efficiency.csv](efficiency.csv), "
            "[bound_sweep.csv](bound_sweep.csv), [summary.json](summary.json).",
        ],
    )


def _plot(rows, sweep, out):
    layouts = sorted({(r["curves"], r["points"]) for r in rows})
    fig, axes = plt.subplots(2, 4, figsize=(16, 7), sharex=True)
    for i, name in enumerate(MIRRORS):
        for j, quantity in enumerate(("sd_A_pct", "surface_median_um")):
            for c, camera in enumerate(("on-axis", "off-axis")):
                ax = axes[i, 2 * j + c]
                for method, (curves, points) in ((m, layout) for m in METHODS for layout in layouts):
                    sel = [
                        r
                        for r in rows
                        if (r["mirror"], r["camera"], r["method"], r["curves"], r["points"])
                        == (name, camera, method, curves, points)
                        and r["sigma_px"] > 0
                    ]
                    if not sel:
                        continue
                    ax.semilogy(
                        [r["sigma_px"] for r in sel],
                        [max(r[quantity], 1e-12) for r in sel],
                        ["s-", "o--", "^-"][METHODS.index(method)],
                        color=f"C{layouts.index((curves, points))}",
                        label=f"{method}, {curves}×{points // curves}",
                        ms=4,
                    )
                ax.set_title(f"{name}, {camera}: {quantity}")
                ax.set_xlabel("σ (px)")
    axes[0, 0].legend(fontsize=6)
    savefig(fig, out / "conic_noise.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, (name, camera) in enumerate((m, c) for m in MIRRORS for c in ("on-axis", "off-axis")):
        sel = [r for r in sweep if (r["mirror"], r["camera"]) == (name, camera)]
        ax.loglog(
            [r["curves"] for r in sel],
            [r["abc_extrapolated_points_per_curve"] * r["curves"] for r in sel],
            "o-",
            color=f"C{k}",
            label=f"{name}, {camera}: A, B, C < 0.5 %",
        )
        ax.loglog(
            [r["curves"] for r in sel],
            [r["both_extrapolated_points_per_curve"] * r["curves"] for r in sel],
            "s--",
            color=f"C{k}",
            label="and height < 1 µm",
        )
    ax.set_xlabel("curves spread over the mirror")
    ax.set_ylabel("total points needed")
    ax.set_title(f"Cramér–Rao bound at {GOAL_SIGMA} px")
    ax.legend(fontsize=7)
    savefig(fig, out / "bound_sweep.png")


if __name__ == "__main__":
    script(main)
