"""The report's momentum scheme (backward differences, Euler-angle rates) against the default (central
differences, rotation logarithm) on the real walks: how far apart, per clip, with time-series plots."""

import numpy as np

import jaxmotion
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


def main(argv=None):
    args = parse(parser("momentum_schemes", __doc__), argv)
    import matplotlib.pyplot as plt

    root = jaxmotion.mocap_dir(args.data)
    paths = sorted((root / "cmu16").glob("*.amc*")) + sorted((root / "bandai-walk").glob("*.bvh*"))
    if args.quick:
        paths = [paths[0], paths[-1]]
    rows, series = [], {}
    for path in progress(paths, desc="clips"):
        motion = jaxmotion.load(path)
        if args.quick:
            motion = jaxmotion.trim(motion, 0, int(2 * motion.frame_rate))
        body = jaxmotion.body_model(motion.skeleton)
        central = jaxmotion.momentum(motion, body)
        report = jaxmotion.momentum(motion, body, scheme="report")
        p, p_r = np.asarray(central.linear), np.asarray(report.linear)
        big_l, big_l_r = np.asarray(central.angular), np.asarray(report.angular)
        dp, dl = np.linalg.norm(p - p_r, axis=1), np.linalg.norm(big_l - big_l_r, axis=1)
        rows.append(
            {
                "clip": motion.name,
                "frames": motion.num_frames,
                "frame_rate": round(motion.frame_rate, 3),
                "mean_|p|": float(np.linalg.norm(p, axis=1).mean()),
                "mean_|dp|": float(dp.mean()),
                "max_|dp|": float(dp.max()),
                "rel_dp": float(dp.mean() / np.linalg.norm(p, axis=1).mean()),
                "mean_|L|": float(np.linalg.norm(big_l, axis=1).mean()),
                "mean_|dL|": float(dl.mean()),
                "max_|dL|": float(dl.max()),
                "rel_dL": float(dl.mean() / np.linalg.norm(big_l, axis=1).mean()),
            }
        )
        series[motion.name] = (np.arange(motion.num_frames) / motion.frame_rate, p, p_r, big_l, big_l_r)
    write_csv(args.out / "scheme_differences.csv", rows)
    summary = {
        key: float(np.median([r[key] for r in rows]))
        for key in ("rel_dp", "rel_dL", "mean_|dp|", "mean_|dL|")
    }
    write_json(args.out / "summary.json", {"median_over_clips": summary, "clips": len(rows)})
    figures = []
    for name in list(series)[:2] + list(series)[-1:]:
        t, p, p_r, big_l, big_l_r = series[name]
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for k, axis_name in enumerate("xyz"):
            axes[0].plot(t, p[:, k], label=f"central p{axis_name}")
            axes[0].plot(t, p_r[:, k], "--", label=f"report p{axis_name}")
            axes[1].plot(t, big_l[:, k], label=f"central L{axis_name}")
            axes[1].plot(t, big_l_r[:, k], "--", label=f"report L{axis_name}")
        axes[0].set_ylabel("linear momentum [kg m/s]")
        axes[1].set_ylabel("angular momentum [kg m²/s]")
        axes[1].set_xlabel("time [s]")
        for a in axes:
            a.legend(ncol=3, fontsize=7)
        fig.suptitle(name)
        figures.append(savefig(fig, args.out / f"{name.rsplit('.', 1)[0]}_momentum.png").name)
    columns = ("clip", "frames", "rel_dp", "rel_dL", "mean_|dp|", "mean_|dL|")
    write_summary(
        args.out,
        "Momentum: the report's finite differences against central ones",
        [
            "The report computes whole-body linear and angular momentum with backward differences and "
            "Euler-angle rates; jaxmotion's default uses central differences and the rotation logarithm. "
            f"Over the {len(rows)} walks (CMU subject 16 and Bandai), the median relative difference is "
            f"**{summary['rel_dp']:.1%} in linear momentum** and **{summary['rel_dL']:.1%} in angular "
            "momentum**. The report states no figure for this; we measure it: Euler-angle rates are not "
            "angular velocities, so the angular momentum moves most, while the linear momentum (positions "
            "only) differs by the backward difference's lag and noise.",
            " ".join(f"![{f}]({f})" for f in figures),
            markdown_table([{k: r[k] for k in columns} for r in rows]),
            "Full table: [scheme_differences.csv](scheme_differences.csv).",
        ],
    )
    print("median over clips:", {k: round(v, 3) for k, v in summary.items()})
    return rows


if __name__ == "__main__":
    script(main)
