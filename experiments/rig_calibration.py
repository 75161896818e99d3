"""Calibration of a whole catadioptric rig from a checkerboard of unknown pose seen in several views.

Rigs: `jaxmirror.rigs.tilted_rig` (8 mm lens, 10 µm pixels, the rig's conic mirrors), the camera tilted
0–3° against the mirror axis and offset 0–5 mm from it. Pattern: a 9 × 6 checkerboard (2 cm squares) at K
random poses around the rig (`rigs.random_views`). Pixel noise: Gaussian, σ in pixels. `calibrate_rig`
starts from the nominal rig (the manufacturer's A, B, C, untilted, on the axis, nominal focal length) and
no pose, and fits the conic, the tilt, the offset, the focal length and every view's pose.

Per cell (rig, K, σ), over trials: each parameter's spread (standard deviation over the trials), its mean
error, the Cramér–Rao bound's standard deviation at the truth (`rig_cramer_rao_bound`) and their ratio; the
RMS reprojection error; the share of trials whose result is `successful`. The cost of ignoring the tilt: the
same data calibrated without the tilt (conic, offset, focal length, poses), its reprojection error and how
far its conic and focal length land from the truth.
"""

import time

import jax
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

NAME = "rig_calibration"
# (mirror, tilt in degrees (about x1, x2), offset in mm (c1, c2))
RIGS = (
    ("hyperboloid", (2.0, -1.0), (3.0, 2.0)),
    ("hyperboloid", (0.0, 0.0), (0.0, 0.0)),
    ("paraboloid", (3.0, 0.0), (0.0, 5.0)),
    ("ellipsoid", (1.0, 1.0), (2.0, -2.0)),
    ("ellipsoid", (0.0, 3.0), (5.0, 0.0)),
)
FIT = ("conic", "tilt", "offset", "focal_length")
NO_TILT = ("conic", "offset", "focal_length")
FULL = {"rigs": RIGS, "views": (3, 10, 20), "noise": (0.1, 0.5, 2.0), "trials": 30}
# the check at 0.5 px on the five rigs (four tilted), 10 views: 100 trials, as 30 resolve a ratio
# only to ±0.26
CRB = {"rigs": RIGS, "views": (10,), "noise": (0.5,), "trials": 100}
DEFAULT = {"rigs": RIGS[:1], "views": (6,), "noise": (0.5,), "trials": 8}
QUICK = {"rigs": RIGS[:1], "views": (6,), "noise": (0.5,), "trials": 3}
GOAL_SIGMA = 0.5


def _values(rig: jm.Rig, names) -> np.ndarray:
    table = {
        "A": rig.mirror.A,
        "B": rig.mirror.B,
        "C": rig.mirror.C,
        "t1": rig.tilt[0],
        "t2": rig.tilt[1],
        "c1": rig.centre[0],
        "c2": rig.centre[1],
        "c3": rig.centre[2],
        "f": rig.focal_length,
        "u0": rig.principal_point[0],
        "v0": rig.principal_point[1],
        "k1": rig.distortion[0],
        "k2": rig.distortion[1],
    }
    return np.array([float(table[n]) for n in names])


def _observe(rig, poses, pattern):
    k = poses.translation.shape[0]
    scene = jax.vmap(lambda r, t: pattern @ r.T + t[None, :])(poses.rotation, poses.translation)
    projection = rig.project(scene.reshape(-1, 3))
    return projection.pixels.reshape(k, -1, 2), projection.ok.reshape(k, -1)


def _calibrate(fit):
    """calibrate_rig over the trials' pixels, one trial after another (one compilation per shape and `fit`):
    vmapped, every trial would run in lockstep until the slowest had converged."""

    def calibrate(nominal, pattern, pixels, visible):
        out = []
        for trial in pixels:
            c = jm.calibrate_rig(nominal, pattern, trial, visible, fit=fit, throw=False)
            out.append((c.parameters, c.rms_residual, c.result == jm.FitResult.successful, c.num_steps))
        return tuple(np.stack([np.asarray(o[i]) for o in out]) for i in range(4))

    return calibrate


def _cell(spec, views, sigma, trials, seed, calibrate, calibrate_no_tilt, ignore_tilt):
    mirror, tilt_deg, offset_mm = spec
    truth = rigs.tilted_rig(
        mirror, tilt=tuple(np.radians(tilt_deg)), offset=tuple(1e-3 * np.asarray(offset_mm))
    )
    nominal = rigs.tilted_rig(mirror)
    pattern = rigs.checkerboard()
    key_views, key_noise = jax.random.split(jax.random.key(seed))
    poses = rigs.random_views(key_views, views)
    pixels, visible = _observe(truth, poses, pattern)
    noisy = pixels[None] + sigma * jax.random.normal(key_noise, (trials,) + pixels.shape)
    started = time.perf_counter()
    theta, rms, ok, steps = jax.block_until_ready(calibrate(nominal, pattern, noisy, visible))
    seconds = time.perf_counter() - started
    bound, _ = jm.rig_cramer_rao_bound(truth, pattern, poses, sigma, visible, fit=FIT)
    names = _names(FIT)
    true = _values(truth, names)
    theta, ok = np.asarray(theta), np.asarray(ok)
    # The spread over every trial is the estimator's; over the successful ones only it would be a selection
    # (a trial ends `poorly_determined` when its own noise made a parameter look undetermined).
    good = theta[ok] if ok.sum() >= 2 else theta
    crb = np.sqrt(np.diagonal(np.asarray(bound)))
    spread = theta.std(axis=0, ddof=1)
    spread_ok = good.std(axis=0, ddof=1)
    row = {
        "mirror": mirror,
        "tilt_deg": float(np.hypot(*tilt_deg)),
        "offset_mm": float(np.hypot(*offset_mm)),
        "views": views,
        "sigma_px": sigma,
        "trials": trials,
        "successful": float(ok.mean()),
        "rms_px": float(np.mean(np.asarray(rms))),
        "steps": float(np.mean(np.asarray(steps))),
        "seconds_per_trial": seconds / trials,
    }
    for i, n in enumerate(names):
        row[f"{n}_true"] = true[i]
        row[f"{n}_bias"] = float(theta[:, i].mean() - true[i])
        row[f"{n}_bias_crb"] = float((theta[:, i].mean() - true[i]) / crb[i])
        row[f"{n}_spread"] = float(spread[i])
        row[f"{n}_crb"] = float(crb[i])
        row[f"{n}_ratio"] = float(spread[i] / crb[i])
        row[f"{n}_ratio_successful"] = float(spread_ok[i] / crb[i])
    if ignore_tilt:
        theta0, rms0, ok0, _ = jax.block_until_ready(calibrate_no_tilt(nominal, pattern, noisy, visible))
        names0 = _names(NO_TILT)
        true0 = _values(truth, names0)
        err = np.abs(np.asarray(theta0) - true0[None, :]).mean(axis=0)
        row["no_tilt_rms_px"] = float(np.mean(np.asarray(rms0)))
        row["no_tilt_successful"] = float(np.asarray(ok0).mean())
        for i, n in enumerate(names0):
            row[f"no_tilt_{n}_abs_error"] = float(err[i])
    return row


def _names(fit):
    groups = {
        "conic": ("A", "B", "C"),
        "tilt": ("t1", "t2"),
        "offset": ("c1", "c2"),
        "focal_length": ("f",),
    }
    return tuple(n for g in ("conic", "tilt", "offset", "focal_length") if g in fit for n in groups[g])


def main(argv=None):
    p = parser(NAME, __doc__)
    p.add_argument("--trials", type=int, default=None, help="trials per cell")
    p.add_argument(
        "--crb", action="store_true", help="the bound check only: five rigs, 10 views, 0.5 px, 100 trials"
    )
    args = parse(p, argv)
    size = QUICK if args.quick else FULL if args.full else CRB if args.crb else DEFAULT
    trials = args.trials or size["trials"]
    started = time.perf_counter()
    calibrate, calibrate_no_tilt = _calibrate(FIT), _calibrate(NO_TILT)
    cells = [
        (spec, views, sigma) for spec in size["rigs"] for views in size["views"] for sigma in size["noise"]
    ]
    rows = []
    for i, (spec, views, sigma) in enumerate(progress(cells, "rig calibration")):
        ignore = (spec[1] != (0.0, 0.0)) and (sigma == GOAL_SIGMA) and views == max(size["views"])
        rows.append(_cell(spec, views, sigma, trials, args.seed + i, calibrate, calibrate_no_tilt, ignore))
    columns = list(dict.fromkeys(k for r in rows for k in r))
    write_csv(args.out / "rig_calibration.csv", [{k: r.get(k, "") for k in columns} for r in rows])
    names = _names(FIT)
    goal = [r for r in rows if r["sigma_px"] == GOAL_SIGMA]
    _plot(goal, names, args.out)
    summary = {"rows": rows, "seconds": time.perf_counter() - started, "trials": trials}
    write_json(args.out / "summary.json", summary)
    _write_summary(args.out, rows, goal, names, trials, summary["seconds"])
    for r in goal:
        print(
            r["mirror"],
            r["tilt_deg"],
            r["offset_mm"],
            r["views"],
            "ratios",
            {n: round(r[f"{n}_ratio"], 3) for n in names},
            "bias/crb",
            {n: round(r[f"{n}_bias_crb"], 2) for n in names},
            "rms",
            round(r["rms_px"], 3),
            "successful",
            round(r["successful"], 2),
            "steps",
            round(r["steps"], 1),
        )
    print(f"{summary['seconds']:.1f} s")
    return summary


def _plot(goal, names, out):
    fig, ax = plt.subplots(figsize=(8, 3.5))
    width = 0.8 / max(len(goal), 1)
    x = np.arange(len(names))
    for i, r in enumerate(goal):
        label = f"{r['mirror']} {r['tilt_deg']:.1f}° {r['offset_mm']:.1f} mm, K={r['views']}"
        ax.bar(x + i * width, [r[f"{n}_ratio"] for n in names], width, label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhspan(0.9, 1.1, color="0.85", zorder=0)
    ax.set_xticks(x + 0.4 - width / 2, names)
    ax.set_ylabel("spread / Cramér–Rao sd")
    ax.set_title(f"calibrate_rig at {GOAL_SIGMA} px: spread over the trials against the bound")
    ax.legend(fontsize=7)
    savefig(fig, out / "rig_calibration_crb.png")


def _write_summary(out, rows, goal, names, trials, seconds):
    table = []
    for r in goal:
        entry = {
            "mirror": r["mirror"],
            "tilt °": r["tilt_deg"],
            "offset mm": r["offset_mm"],
            "K": r["views"],
            "ok": r["successful"],
            "rms px": r["rms_px"],
        }
        entry |= {f"{n} ratio": r[f"{n}_ratio"] for n in names}
        table.append(entry)
    tilt = [
        {
            "mirror": r["mirror"],
            "tilt °": r["tilt_deg"],
            "offset mm": r["offset_mm"],
            "rms px (tilt fitted)": r["rms_px"],
            "rms px (tilt ignored)": r["no_tilt_rms_px"],
            "f error mm (ignored)": 1e3 * r["no_tilt_f_abs_error"],
            "f crb mm (fitted)": 1e3 * r["f_crb"],
            "c1 error mm (ignored)": 1e3 * r["no_tilt_c1_abs_error"],
        }
        for r in rows
        if "no_tilt_rms_px" in r
    ]
    sd = [
        {"mirror": r["mirror"], "tilt °": r["tilt_deg"], "K": r["views"], "σ px": r["sigma_px"]}
        | {f"{n} crb": r[f"{n}_crb"] for n in names}
        for r in rows
    ]
    ratios = np.array([[r[f"{n}_ratio"] for n in names] for r in goal])
    bias = [
        {"mirror": r["mirror"], "tilt °": r["tilt_deg"], "offset mm": r["offset_mm"]}
        | {f"{n} bias/crb": r[f"{n}_bias_crb"] for n in names}
        | {f"{n} ratio (successful)": r[f"{n}_ratio_successful"] for n in names}
        for r in goal
    ]
    half_width = 1.96 / np.sqrt(2 * (trials - 1))
    sections = [
        f"`calibrate_rig` from the nominal rig and no pose, {trials} trials per cell, {seconds:.0f} s in all "
        "(`--crb`: the five rigs, four tilted, at 10 views, 0.5 px, 100 trials; `--full`: five rigs, 3/10/20 "
        "views, 0.1/0.5/2 px, 30 trials). Every trial counts in the spread, whatever its `result`: the "
        "successful ones alone would be a selection (a trial ends `poorly_determined` where its own noise made "
        "a parameter look undetermined); `ok` is the share that ended `successful`.",
        "![spread against the bound](rig_calibration_crb.png)",
        f"### Spread over the trials / Cramér–Rao bound at {GOAL_SIGMA} px\n\n" + markdown_table(table),
        f"Ratios at {GOAL_SIGMA} px range {ratios.min():.2f}–{ratios.max():.2f} "
        f"({np.mean(np.abs(ratios - 1) <= 0.1) * 100:.0f} % within 10 % of the bound, "
        f"{np.mean(np.abs(ratios - 1) <= half_width) * 100:.0f} % within ±{half_width:.2f}). With {trials} "
        f"trials a ratio's own 95 % half-width is about ±{half_width:.2f} (a sample standard deviation's "
        "relative standard error is 1/√(2(N − 1))): 30 trials resolve ±0.26, 100 ±0.14; ±0.10 needs about "
        "200.",
        "### Mean error / bound, and the spread of the successful trials only\n\n"
        + markdown_table(bias)
        + f"\n\nA mean error of b bound standard deviations is significant beyond |b| > {1.96 / np.sqrt(trials):.2f} "
        f"({trials} trials). The maximum-likelihood estimate's bias is of order σ², relative to its spread of "
        "order σ: where the model is curved (the conic's B and C against the tilt and the poses) it is the "
        "first departure from the bound.",
        "### The bound's standard deviations (physical units: m, rad)\n\n" + markdown_table(sd),
        "### The cost of ignoring the tilt\n\n"
        + (markdown_table(tilt) if tilt else "(no tilted rig at the goal noise in this run)")
        + "\n\nWithout the tilt the offset and the focal length absorb what they can of it; the rest stays "
        "in the reprojection error.",
        "No paper gives these figures (Gonçalves & Araújo calibrate the conic with the camera known); the "
        "bound is the reference. A sphere's tilt and offset are one freedom (a rotation about its centre): "
        "`calibrate_rig` reports `rank_deficient` when both are fitted, so the sphere is left out here.",
        "Table: [rig_calibration.csv](rig_calibration.csv), [summary.json](summary.json).",
    ]
    write_summary(out, "Rig calibration: tilted mirror, checkerboard of unknown pose", sections)


if __name__ == "__main__":
    script(main)
