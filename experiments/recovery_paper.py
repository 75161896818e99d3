"""Gonçalves & Araújo, section 4, reproduced with the paper's system and the corrected (specular) one side by side.

Rig: `jaxmirror.rigs` (8 mm lens, 10 µm pixels, 1024 × 1024 image, camera 8 mm / 5 mm off the mirror axis;
mirrors of a few centimetres, 6 cm above the camera; a 10 cm square 25 cm to the side; a 12 cm floor segment).
Ground truth: `project_curve` (exact mirror points and exact image flow). Errors:

- point error: ‖x̂ − x‖ / ‖x‖ per sample; "max relative error" is its maximum over the curve;
- coordinate error (the paper's Figures 4 and 8): |x̂_k − x_k| / max_τ |x_k|, per coordinate, in %.

Figures: 3–5 the square on the ellipsoid from the known start (coordinates, errors, 3-D); 6 the closed square
from a start depth 10 % off by matching start and end; 7–8 the line segment with the start from the conic fit
of three of its points; 9 the square on the hyperboloid. Noise study: image noise 0–2 px (the flow from a
Savitzky–Golay differentiator) × start depth off by 0.1 / 1 / 5 %, median and spread over trials.
"""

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

NAME = "recovery_paper"
NOISE_PX = (0.0, 0.25, 0.5, 1.0, 2.0)
START_ERRORS = (0.001, 0.01, 0.05)
METHODS = ("specular", "paper")
STYLE = {
    "truth": dict(color="k", lw=2.2, alpha=0.45),
    "specular": dict(ls="--", color="C0"),
    "paper": dict(ls=":", color="C3", lw=1.8),
}


def _sides(vertices):
    return vertices, jnp.roll(vertices, -1, axis=0)


@eqx.filter_jit
def _project(camera, mirror, starts, ends, taus):
    """Every segment `starts[k] → ends[k]` projected exactly through the mirror (one compile for all rigs)."""
    return jax.vmap(lambda a, b: jm.project_curve(camera, mirror, jm.LineSegment(a, b), taus))(starts, ends)


def _pieces(camera, taus, sides, flow=True):
    """`recover_path` pieces in pixels (what a tracker gives), with the exact flow or none."""
    pixels = jax.vmap(jax.vmap(camera.metric_to_pixel))(sides.image_points)
    flows = sides.image_flow / camera.pixel_pitch
    return [
        (taus, pixels[k], sides.scene_points[k], flows[k] if flow else None) for k in range(pixels.shape[0])
    ]


def _point_error(estimate, truth):
    return np.linalg.norm(estimate - truth, axis=-1) / np.linalg.norm(truth, axis=-1)


def _coordinate_error(estimate, truth):
    return 100 * np.abs(estimate - truth) / np.max(np.abs(truth), axis=-2, keepdims=True)


def _recover_all(camera, pieces, x0):
    return {
        m: np.concatenate(
            [np.asarray(r.mirror_points) for r in jm.recover_path(camera, pieces, x0, method=m)]
        )
        for m in METHODS
    }


def _coordinates_figure(tau, truth, recovered, title):
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(tau, 100 * truth[:, k], label="true", **STYLE["truth"])
        for m in METHODS:
            ax.plot(tau, 100 * recovered[m][:, k], label=f"{m} system", **STYLE[m])
        ax.set_ylabel(f"x{k + 1} (cm)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("τ")
    return fig


def _error_figure(tau, truth, recovered, title):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, m in zip(axes, METHODS, strict=True):
        err = _coordinate_error(recovered[m], truth)
        for k in range(3):
            ax.semilogy(tau, np.maximum(err[:, k], 1e-14), label=f"x{k + 1}")
        ax.semilogy(
            tau, np.maximum(100 * _point_error(recovered[m], truth), 1e-14), "k", lw=0.8, label="‖x̂ − x‖/‖x‖"
        )
        ax.set_title(f"{m} system")
        ax.set_xlabel("τ")
    axes[0].set_ylabel("relative error (%)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    return fig


def _figure_3d(curves, title):
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for label, (points, style) in curves.items():
        ax.plot(*(100 * points.T), label=label, **style)
    ax.set_xlabel("x1 (cm)")
    ax.set_ylabel("x2 (cm)")
    ax.set_zlabel("x3 (cm)")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return fig


def _summary(truth, recovered):
    out = {}
    for m in METHODS:
        err = _coordinate_error(recovered[m], truth)
        out[m] = {
            "max_relative_error": float(np.max(_point_error(recovered[m], truth))),
            "max_coordinate_error_percent": [float(e) for e in np.max(err, axis=0)],
        }
    return out


def _noise_study(camera, taus, sides, args, trials):
    """Median and spread of the max relative error over `trials` noisy trials per (noise, start error)."""
    clean = _pieces(camera, taus, sides, flow=False)
    pixels = jnp.stack([p[1] for p in clean])
    truth = jnp.concatenate(list(sides.mirror_points))
    ray0 = sides.image_points[0, 0]
    true_depth = jnp.linalg.norm(sides.mirror_points[0, 0] - camera.centre)
    window = 2 * (taus.shape[0] // 8) + 1

    @eqx.filter_jit
    def errors(noisy_pixels, relative_start):
        def one(noisy, rel):
            x0 = jm.point_on_ray(camera, ray0, true_depth * (1 + rel), pixels=False)
            pieces = [(taus, noisy[k], sides.scene_points[k], None) for k in range(noisy.shape[0])]
            out = {}
            for m in METHODS:
                rec = jm.recover_path(
                    camera, pieces, x0, method=m, flow_window=window, flow_order=3, diagnostics=False
                )
                x = jnp.concatenate([r.mirror_points for r in rec])
                out[m] = jnp.max(jnp.linalg.norm(x - truth, axis=1) / jnp.linalg.norm(truth, axis=1))
            return out

        return jax.vmap(one)(noisy_pixels, relative_start)

    rng = np.random.default_rng(args.seed)
    rows = []
    for sigma in progress(NOISE_PX, desc="noise study"):
        for start_error in START_ERRORS:
            noise = sigma * rng.standard_normal((trials, *pixels.shape))
            signs = rng.choice([-1.0, 1.0], size=trials)
            result = errors(pixels[None] + noise, start_error * signs)
            row = {"noise_px": sigma, "start_error": start_error, "trials": trials, "sg_window": window}
            for m in METHODS:
                e = np.asarray(result[m])
                q = np.percentile(e, [0, 25, 50, 75, 100])
                row |= {
                    f"{m}_min": q[0],
                    f"{m}_q25": q[1],
                    f"{m}_median": q[2],
                    f"{m}_q75": q[3],
                    f"{m}_max": q[4],
                }
            rows.append(row)
    return rows


def _noise_figure(rows):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, m in zip(axes, METHODS, strict=True):
        for i, start_error in enumerate(START_ERRORS):
            sel = [r for r in rows if r["start_error"] == start_error]
            x = np.array([r["noise_px"] for r in sel]) + 0.03 * (i - 1)
            med = np.array([r[f"{m}_median"] for r in sel])
            lo = med - np.array([r[f"{m}_q25"] for r in sel])
            hi = np.array([r[f"{m}_q75"] for r in sel]) - med
            ax.errorbar(
                x,
                100 * med,
                yerr=100 * np.stack([lo, hi]),
                marker="o",
                capsize=3,
                label=f"start off {100 * start_error:g} %",
            )
        ax.set_yscale("log")
        ax.set_xlabel("image noise σ (px)")
        ax.set_title(f"{m} system (median, 25–75 %)")
    axes[0].set_ylabel("max relative error (%)")
    axes[0].legend(fontsize=8)
    return fig


# The paper's section 4 in words: its figures' axis values did not survive the text we have, so its claims
# are the statements beside each figure.
PAPER_CLAIMS = {
    "square_ellipsoid_known_start": (
        "Figs. 3–5",
        "errors small for all coordinates; the curve does not close",
    ),
    "segment_ellipsoid_conic_start": ("Figs. 7–8", "start from three points' conic fit; errors small"),
    "square_hyperboloid_known_start": ("Fig. 9", "also good on the hyperbolic mirror"),
}


def _write_summary(out, summary, n, trials):
    rows = []
    for key, (figures, claim) in PAPER_CLAIMS.items():
        s = summary[key]
        rows.append(
            {
                "case": key.replace("_", " "),
                "paper": f"{figures}: {claim}",
                "specular: max point error": s["specular"]["max_relative_error"],
                "paper's system: max point error": s["paper"]["max_relative_error"],
                "paper's system: max coordinate error (%)": max(s["paper"]["max_coordinate_error_percent"]),
            }
        )
    closed = [
        {
            "system": m,
            "result": c["result"],
            "start depth error": c["depth_error_relative"],
            "closing gap (m)": c["gap_m"],
            "steps": c["steps"],
        }
        for m, c in summary["closed_square_ellipsoid"].items()
        if isinstance(c, dict) and "result" in c
    ]
    write_summary(
        out,
        "Mirror recovery: Gonçalves & Araújo, section 4, with the paper's system and the corrected one",
        [
            f"A known scene curve seen in an ellipsoidal or hyperbolic mirror ({n} image samples per side) is "
            "recovered point by point by integrating the paper's ODE along the image curve. The paper's "
            "system as written (its 5×3 rows) has rank 2, so the depth along each ray is not fixed and "
            "drifts; the corrected 'specular' system adds the law of reflection's tangency row. The paper's "
            "figure axes did not survive the text we have, so its claims are its statements (below). Point "
            "error: ‖x̂ − x‖ / ‖x‖, its maximum over the curve; coordinate error as in the paper's Figs. 4 "
            "and 8, in % of each coordinate's range.",
            markdown_table(rows),
            "What differs and why: the paper's system reproduces its figures' picture (small errors, a "
            "square that does not close from a known start), and the corrected "
            "system recovers the same curves to integration accuracy. The paper attributes the gap of the "
            "open square to the start; in its own system the rank-2 drift contributes too.",
            "![Fig. 3](fig3_square_coordinates.png) ![Fig. 4](fig4_square_relative_error.png) "
            "![Fig. 5](fig5_square_3d.png)",
            "### The closed square (the paper's Fig. 6)\n\nThe start depth is found by matching the "
            "contour's start and end from a guess 10 % off; the paper reports a closed curve.\n\n"
            + markdown_table(closed)
            + "\n\n![Fig. 6](fig6_closed_square.png)",
            "### The segment from a conic start (Figs. 7–8) and the hyperboloid (Fig. 9)\n\n"
            "![Fig. 7](fig7_segment_coordinates.png) ![Fig. 8](fig8_segment_relative_error.png) "
            "![Fig. 9](fig9_hyperboloid_coordinates.png) ![Fig. 9b](fig9b_hyperboloid_relative_error.png)",
            f"### Noise study (not in the paper)\n\nImage noise 0–2 px and start depth 0.1–5 % off, "
            f"{trials} trials per cell: [noise_study.csv](noise_study.csv).\n\n![noise](noise_study.png)",
        ],
    )


def main(argv=None):
    args = parse(parser(NAME, __doc__.splitlines()[0]), argv)
    n = 41 if args.quick else 201
    trials = 5 if args.quick else 20
    taus = jnp.linspace(0.0, 1.0, n)
    camera, ellipsoid = rigs.rig("ellipsoid", off_axis=True)
    hyperboloid = rigs.mirror("hyperboloid")
    square, segment = rigs.square(), rigs.segment()
    summary = {
        "rig": {
            "focal_length_m": rigs.FOCAL_LENGTH,
            "pixel_pitch_m": rigs.PIXEL_PITCH,
            "image_size_px": rigs.IMAGE_SIZE,
            "camera_centre_m": rigs.OFF_AXIS_CENTRE,
            "ellipsoid": "Conic.ellipsoid(0.10, 0.03, 0.04)",
            "hyperboloid": "Conic.hyperboloid(0.04, 0.02, 0.02)",
            "square_vertices_m": square.vertices,
            "segment_m": [segment.start, segment.end],
            "samples_per_side": n,
        }
    }
    square_tau = np.concatenate([k + np.asarray(taus) for k in range(4)])

    # Figures 3–5: the square on the ellipsoid, known start.
    # Every curve is projected in one batch per mirror: the square's four sides and the segment.
    starts, ends = _sides(square.vertices)
    starts = jnp.concatenate([starts, segment.start[None]])
    ends = jnp.concatenate([ends, segment.end[None]])
    on_ellipsoid = _project(camera, ellipsoid, starts, ends, taus)
    on_hyperboloid = _project(camera, hyperboloid, starts, ends, taus)
    sides = jax.tree_util.tree_map(lambda a: a[:4], on_ellipsoid)
    truth = np.concatenate(list(np.asarray(sides.mirror_points)))
    pieces = _pieces(camera, taus, sides)
    recovered = _recover_all(camera, pieces, sides.mirror_points[0, 0])
    title = "square on the ellipsoid, known start"
    savefig(
        _coordinates_figure(square_tau, truth, recovered, title), args.out / "fig3_square_coordinates.png"
    )
    savefig(_error_figure(square_tau, truth, recovered, title), args.out / "fig4_square_relative_error.png")
    curves = {"true": (truth, STYLE["truth"])} | {f"{m} system": (recovered[m], STYLE[m]) for m in METHODS}
    savefig(_figure_3d(curves, title), args.out / "fig5_square_3d.png")
    summary["square_ellipsoid_known_start"] = _summary(truth, recovered)

    # Figure 6: the closed square, start depth found by matching start and end from 10 % off.
    true_depth = float(jnp.linalg.norm(sides.mirror_points[0, 0] - camera.centre))
    closed = {}
    # (--quick skips the paper's system here: its solve runs to the step limit and only shows that it fails.)
    for m in progress(METHODS[:1] if args.quick else METHODS, desc="closed square"):
        found = jm.closed_contour_start(camera, pieces, 1.1 * true_depth, method=m, max_steps=20, throw=False)
        closed[m] = {
            "result": str(found.result).split("<")[-1].rstrip(">") or "successful",
            "successful": bool(found.result == jm.ContourResult.successful),
            "depth_error_relative": float(found.depth) / true_depth - 1,
            "gap_m": float(found.gap),
            "sensitivity": float(found.sensitivity),
            "steps": int(found.steps),
            "points": np.concatenate([np.asarray(r.mirror_points) for r in found.pieces]),
        }
    curves = {"true": (truth, STYLE["truth"])} | {
        f"{m} system ({'closed' if closed[m]['successful'] else 'failed'})": (closed[m]["points"], STYLE[m])
        for m in closed
    }
    savefig(
        _figure_3d(curves, "closed square: start from matching start and end"),
        args.out / "fig6_closed_square.png",
    )
    summary["closed_square_ellipsoid"] = {
        m: {k: v for k, v in c.items() if k != "points"} for m, c in closed.items()
    }
    summary["closed_square_ellipsoid"]["true_depth_m"] = true_depth
    summary["closed_square_ellipsoid"]["start_guess"] = "true depth + 10 %"

    # Figures 7–8: the line segment, start from the conic fitted to three of its points.
    line = jax.tree_util.tree_map(lambda a: a[4:], on_ellipsoid)
    line_pieces = _pieces(camera, taus, line)
    fit = jm.conic_start(camera, line_pieces[0][1], line_pieces[0][2], throw=False)
    line_truth = np.asarray(line.mirror_points[0])
    line_recovered = _recover_all(camera, line_pieces, fit.start)
    title = "line segment on the ellipsoid, start from the conic fit"
    savefig(
        _coordinates_figure(np.asarray(taus), line_truth, line_recovered, title),
        args.out / "fig7_segment_coordinates.png",
    )
    savefig(
        _error_figure(np.asarray(taus), line_truth, line_recovered, title),
        args.out / "fig8_segment_relative_error.png",
    )
    summary["segment_ellipsoid_conic_start"] = _summary(line_truth, line_recovered) | {
        "conic_fit_result": str(fit.fit.result).split("<")[-1].rstrip(">") or "successful",
        "conic_ray_hit": bool(fit.hit),
        "start_relative_error": float(
            np.linalg.norm(np.asarray(fit.start) - line_truth[0]) / np.linalg.norm(line_truth[0])
        ),
        "conic_true": [float(v) for v in (ellipsoid.A, ellipsoid.B, ellipsoid.C)],
        "conic_fitted": [float(v) for v in (fit.fit.conic.A, fit.fit.conic.B, fit.fit.conic.C)],
    }

    # Figure 9: the square on the hyperboloid, known start.
    hyper = jax.tree_util.tree_map(lambda a: a[:4], on_hyperboloid)
    hyper_truth = np.concatenate(list(np.asarray(hyper.mirror_points)))
    hyper_recovered = _recover_all(camera, _pieces(camera, taus, hyper), hyper.mirror_points[0, 0])
    title = "square on the hyperboloid, known start"
    savefig(
        _coordinates_figure(square_tau, hyper_truth, hyper_recovered, title),
        args.out / "fig9_hyperboloid_coordinates.png",
    )
    savefig(
        _error_figure(square_tau, hyper_truth, hyper_recovered, title),
        args.out / "fig9b_hyperboloid_relative_error.png",
    )
    summary["square_hyperboloid_known_start"] = _summary(hyper_truth, hyper_recovered)

    # Noise study on the ellipsoid's square.
    rows = _noise_study(camera, taus, sides, args, trials)
    write_csv(args.out / "noise_study.csv", rows)
    savefig(_noise_figure(rows), args.out / "noise_study.png")
    summary["noise_study"] = rows
    write_json(args.out / "summary.json", summary)
    _write_summary(args.out, summary, n, trials)
    for key in (
        "square_ellipsoid_known_start",
        "segment_ellipsoid_conic_start",
        "square_hyperboloid_known_start",
    ):
        s = summary[key]
        print(
            f"{key}: max relative error specular {s['specular']['max_relative_error']:.2e}, paper {s['paper']['max_relative_error']:.2e}"
        )
    for m, c in summary["closed_square_ellipsoid"].items():
        if isinstance(c, dict):
            print(
                f"closed square ({m}): {c['result']}, depth error {c['depth_error_relative']:.2e}, sensitivity {c['sensitivity']:.2e}"
            )
    return summary


if __name__ == "__main__":
    script(main)
