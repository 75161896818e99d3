"""The report's threshold study (Di Domenico, Figures 4-10), on the CMU walks and on the Bandai walks.

Protocol. Clips are resampled to 30 fps (CMU is recorded at 120 fps; Bandai is 30 fps) and compared over
windows of 10 frames (1/3 s, Kovar's choice). Distances: the point-cloud distance as a root-mean-square
distance in metres between the two windows' joint positions after the best floor alignment; linear and
angular momentum distances at the windows' middle frames, B's momenta turned by the pair's alignment (what a
transition sees). Transitions are the local minima of `max_k d_k / tau_k` within all thresholds; the graph is
pruned to its largest strongly connected component, and its density `2|E| / (|V|(|V| - 1))` and its average
transition distance (mean point-cloud distance, metres, over the transitions of the pruned graph) are measured.

Ranges. The report's ranges are garbled in its text (its point-cloud threshold starts at 0.003 m, its momentum
thresholds run 10-100 and 1.5-15 in its units, ten equal steps each). Ours come from the measured
distributions (see `jaxmotion.threshold_ranges`): the point-cloud threshold between the 2nd and 60th percentiles of the
point-cloud distance at its local minima, the momentum thresholds between the 10th and 90th percentiles of the
momentum distances at those minima. The sweeps are the report's: the point-cloud threshold (10), linear
times angular (100), and all three (1000).
"""

import time

import jax.numpy as jnp
import numpy as np

import jaxmotion
from experiments import _common

RATE, WINDOW = 30.0, 10
STEPS = 10  # the report's ten thresholds per axis (--full: 1110 graphs per dataset)
STEPS_DEFAULT = 6  # the default run: 258 graphs per dataset, the same ranges on a coarser grid
KEPT = 0.25
PC_LOW, PC_HIGH, MOMENTUM_LOW, MOMENTUM_HIGH = 0.02, 0.60, 0.10, 0.90
CMU_CLIPS_QUICK, BANDAI_CLIPS_QUICK, STEPS_QUICK = 3, 4, 4


def load_clips(folder, pattern, limit):
    return [jaxmotion.at_rate(jaxmotion.load(p), RATE) for p in sorted(folder.glob(pattern))[:limit]]


def build_database(motions):
    """The clips' concatenation and database (`jaxmotion.clip_database`, float32 kernels)."""
    lib = jaxmotion.clip_database(motions, window=WINDOW, dtype=jnp.float32)
    return lib.motion, lib.database


def spearman(x, y):
    keep = np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 3:
        return float("nan")
    rx, ry = (np.argsort(np.argsort(v[keep])).astype(float) for v in (x, y))
    return float(np.corrcoef(rx, ry)[0, 1])


def reduction(ours, reference):
    """How far `ours` is below `reference`, in percent of it."""
    return 100.0 * (reference - ours) / reference if reference and np.isfinite(reference) else float("nan")


def claims(table, ranges):
    """Our figures beside the report's claims (its Section 3.2)."""
    metric = np.array([r["metric"] for r in table])
    get = lambda key, m: np.array([r[key] for r in table])[metric == m]
    pc_d, pc_a = get("density", "point_cloud"), get("average_distance", "point_cloud")
    mo_d, mo_a = get("density", "momentum"), get("average_distance", "momentum")
    hy_d, hy_a = get("density", "hybrid"), get("average_distance", "hybrid")
    lin, ang = ranges["linear"], ranges["angular"]
    hy_lin, hy_ang = get("linear", "hybrid"), get("angular", "hybrid")
    mo_lin, mo_ang = get("linear", "momentum"), get("angular", "momentum")
    fixed = (hy_lin == lin[0]) & (hy_ang == ang[0])  # the report's Figures 9-10: lowest momentum thresholds
    mo_fixed = mo_ang == ang[0]  # Figures 6-7: angular threshold at its lowest
    nanmin = lambda x: float(np.nanmin(x)) if np.isfinite(x).any() else float("nan")
    nanmax = lambda x: float(np.nanmax(x)) if np.isfinite(x).any() else float("nan")
    fig9 = [reduction(h, p) for h, p in zip(hy_a[fixed], pc_a, strict=True)]
    # A pruned graph of a few nodes has a density near its maximum (2 nodes, 2 edges: D = 2), so the highest
    # densities are also compared among the graphs that keep at least a quarter of the frames.
    big_max = lambda m: nanmax(np.where(get("frames_kept", m) >= KEPT, get("density", m), np.nan))
    return [
        (
            "hybrid avg distance below point cloud's, lowest of each (%)",
            "up to 19",
            reduction(nanmin(hy_a), nanmin(pc_a)),
        ),
        (
            "hybrid avg distance below point cloud's, Fig. 9 setting, best threshold (%)",
            "up to 19",
            nanmax(fig9),
        ),
        (
            "hybrid density below point cloud's, highest of each (%)",
            "18.85",
            reduction(nanmax(hy_d), nanmax(pc_d)),
        ),
        (
            "hybrid avg distance below momentum's, lowest of each (%)",
            "up to 97",
            reduction(nanmin(hy_a), nanmin(mo_a)),
        ),
        (
            f"hybrid density below point cloud's, highest of each, graphs keeping >= {KEPT:.0%} of frames (%)",
            "18.85",
            reduction(big_max("hybrid"), big_max("point_cloud")),
        ),
        ("hybrid density below momentum's, highest of each (%)", "70", reduction(nanmax(hy_d), nanmax(mo_d))),
        (
            f"hybrid density below momentum's, highest of each, graphs keeping >= {KEPT:.0%} of frames (%)",
            "70",
            reduction(big_max("hybrid"), big_max("momentum")),
        ),
        (
            "momentum's lowest avg distance above point cloud's (%)",
            "much higher",
            -reduction(nanmin(mo_a), nanmin(pc_a)),
        ),
        (
            "point cloud: avg distance vs threshold (Spearman)",
            "increases",
            spearman(ranges["point_cloud"], pc_a),
        ),
        ("point cloud: density vs threshold (Spearman)", "increases", spearman(ranges["point_cloud"], pc_d)),
        (
            "momentum: avg distance vs linear threshold, Fig. 6 (Spearman)",
            "decreases",
            spearman(mo_lin[mo_fixed], mo_a[mo_fixed]),
        ),
        (
            "momentum: density vs linear threshold, Fig. 7 (Spearman)",
            "increases",
            spearman(mo_lin[mo_fixed], mo_d[mo_fixed]),
        ),
        (
            "hybrid: density vs point-cloud threshold, Fig. 10 (Spearman)",
            "decreases",
            spearman(ranges["point_cloud"], hy_d[fixed]),
        ),
    ]


def plot(out, name, table, ranges):
    import matplotlib.pyplot as plt

    metric = np.array([r["metric"] for r in table])
    col = lambda key, m: np.array([r[key] for r in table])[metric == m]
    pc = ranges["point_cloud"] * 100
    lin, ang = ranges["linear"], ranges["angular"]
    figures = {}

    def line(fig_no, x, ys, xlabel, ylabel, title):
        fig, ax = plt.subplots(figsize=(5, 3.4))
        for label, y in ys:
            ax.plot(x, y, "o-", label=label)
        ax.set(xlabel=xlabel, ylabel=ylabel, title=f"{name}: {title}")
        ax.grid(alpha=0.3)
        if len(ys) > 1:
            ax.legend()
        figures[fig_no] = _common.savefig(fig, out / f"{name}_fig{fig_no}.png")

    line(
        4,
        pc,
        [("point cloud", col("average_distance", "point_cloud"))],
        "threshold [m] x 1e-2",
        "average distance [m]",
        "point cloud (Fig. 4)",
    )
    line(
        5,
        pc,
        [("point cloud", col("density", "point_cloud"))],
        "threshold [m] x 1e-2",
        "edge density",
        "point cloud (Fig. 5)",
    )
    mo_fixed = col("angular", "momentum") == ang[0]
    line(
        6,
        lin,
        [("momentum", col("average_distance", "momentum")[mo_fixed])],
        "linear momentum threshold [kg m/s]",
        "average distance [m]",
        f"momentum, angular {ang[0]:.2f} (Fig. 6)",
    )
    line(
        7,
        lin,
        [("momentum", col("density", "momentum")[mo_fixed])],
        "linear momentum threshold [kg m/s]",
        "edge density",
        f"momentum, angular {ang[0]:.2f} (Fig. 7)",
    )
    fixed = (col("linear", "hybrid") == lin[0]) & (col("angular", "hybrid") == ang[0])
    line(
        9,
        pc,
        [
            ("hybrid", col("average_distance", "hybrid")[fixed]),
            ("point cloud", col("average_distance", "point_cloud")),
        ],
        "point-cloud threshold [m] x 1e-2",
        "average distance [m]",
        "hybrid vs point cloud (Fig. 9)",
    )
    line(
        10,
        pc,
        [("hybrid", col("density", "hybrid")[fixed]), ("point cloud", col("density", "point_cloud"))],
        "point-cloud threshold [m] x 1e-2",
        "edge density",
        "hybrid vs point cloud (Fig. 10)",
    )
    # Figure 8 of the report is an excerpt of its hybrid table; ours shows the whole slice at the middle
    # point-cloud threshold as two maps.
    middle = col("point_cloud", "hybrid") == ranges["point_cloud"][len(pc) // 2]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key in zip(axes, ("average_distance", "density"), strict=True):
        grid = col(key, "hybrid")[middle].reshape(len(lin), len(ang))
        im = ax.imshow(grid, origin="lower", aspect="auto", extent=(ang[0], ang[-1], lin[0], lin[-1]))
        fig.colorbar(im, ax=ax, label=key.replace("_", " "))
        ax.set(xlabel="angular threshold [kg m²/s]", ylabel="linear threshold [kg m/s]")
    fig.suptitle(
        f"{name}: hybrid at point-cloud threshold {ranges['point_cloud'][len(pc) // 2]:.4f} m (Fig. 8)"
    )
    figures[8] = _common.savefig(fig, out / f"{name}_fig8.png")
    return figures


def study(name, motions, out, steps):
    start = time.perf_counter()
    _, db = build_database(motions)
    db.point_cloud.block_until_ready()
    db_seconds = time.perf_counter() - start
    ranges = jaxmotion.threshold_ranges(
        db,
        steps,
        point_cloud=(PC_LOW, PC_HIGH),
        momentum=(MOMENTUM_LOW, MOMENTUM_HIGH),
    )
    grid = jaxmotion.report_configurations(ranges)
    thresholds = grid.thresholds
    rows = list(zip(grid.metric, grid.point_cloud, grid.linear, grid.angular, strict=True))
    start = time.perf_counter()
    result = jaxmotion.sweep(db, thresholds, progress=lambda it: _common.progress(it, desc=f"{name} sweep"))
    sweep_seconds = time.perf_counter() - start
    table = []
    for k, (metric, pc, lin, ang) in enumerate(rows):
        table.append(
            dict(
                dataset=name,
                metric=metric,
                point_cloud=pc,
                linear=lin,
                angular=ang,
                candidates=int(result.candidates[k]),
                nodes=int(result.nodes[k]),
                edges=int(result.edges[k]),
                transitions=int(result.transitions[k]),
                density=float(result.density[k]),
                average_distance=float(result.average_distance[k]),
                density_full=float(result.density_full[k]),
                average_distance_full=float(result.average_distance_full[k]),
                frames_kept=float(result.frames_kept[k]),
            )
        )
    timing = dict(
        dataset=name,
        clips=len(motions),
        frames=sum(db.clip_frames),
        windows=int(db.clip.shape[0]),
        configurations=len(rows),
        database_seconds=db_seconds,
        sweep_seconds=sweep_seconds,
        total_seconds=db_seconds + sweep_seconds,
        ms_per_graph=1e3 * sweep_seconds / len(rows),
    )
    return table, ranges, timing


def _write_summary(out, all_claims, timings, names, steps):
    figure = lambda n, k: f"![{n} Fig. {k}]({n}_fig{k}.png)"
    claims_table = []
    for claim in dict.fromkeys(c["claim"] for c in all_claims):
        row = {"claim (report Section 3.2)": claim}
        for c in all_claims:
            if c["claim"] == claim:
                row["report"] = c["report"]
                row[c["dataset"]] = round(c["ours"], 2)
        claims_table.append(row)
    sizes = ", ".join(f"{t['dataset']}: {t['clips']} clips, {t['frames']} frames" for t in timings)
    _common.write_summary(
        out,
        "Threshold study: the report's Figures 4–10 (point cloud, momentum, hybrid)",
        [
            "Motion graphs built from the point-cloud, momentum and hybrid metrics over a sweep of thresholds "
            f"({steps} per axis; the report uses 10, `--full`), on {sizes} at 30 fps. Each graph is pruned "
            "to its largest strongly connected component; we measure its density and its average transition "
            "distance (m). The report's claims for the hybrid metric are beside ours "
            "(percent below the other metric; positive agrees with the report).",
            _common.markdown_table(claims_table),
            "### What differs and why\n\n"
            "- *Threshold ranges.* The report's ranges are garbled in its text (its point-cloud threshold "
            "starts at 0.003 m, its momentum ones run 10–100 and 1.5–15 in unstated units), so ours come from "
            "the measured distance distributions (percentiles at the local minima). 'Lowest of each' and "
            "'highest of each' depend on where a range ends, so those rows move with the ranges.\n"
            "- *The 19 %.* In the report's Fig. 9 setting (momentum thresholds at their lowest) the hybrid "
            "graph's average transition distance is below the point cloud's by about as much as the report "
            "says, or more; at each metric's own lowest threshold the two nearly agree.\n"
            "- *The 18.85 % and 70 % (density).* A pruned graph of a few nodes has a density near its maximum "
            "(two nodes, two edges: 2), so the highest density over a sweep is set by tiny graphs; among graphs "
            "that keep at least a quarter of the frames the hybrid is far sparser than momentum, as the "
            "report says, but in our data it is not sparser than the point-cloud graph (the 18.85 % does not "
            "reproduce).\n"
            "- *The 97 %.* The hybrid's lowest average distance is well below momentum's (momentum alone does "
            "not look at poses), by less than 97 %: the size of the gap follows the momentum thresholds' range, "
            "which the report does not give legibly.",
            "### Figures (CMU)\n\n" + " ".join(figure("cmu", k) for k in (4, 6, 9, 10)),
            "### Figures (Bandai)\n\n" + " ".join(figure("bandai", k) for k in (4, 6, 9, 10)),
            "Figures 5, 7 and 8: "
            + ", ".join(f"[{n} Fig. {k}]({n}_fig{k}.png)" for n in names for k in (5, 7, 8))
            + ". Tables: [claims.csv](claims.csv), [sweep.csv](sweep.csv), [timing.csv](timing.csv).",
        ],
    )


def main(argv=None):
    args = _common.parse(_common.parser("threshold_study", __doc__.splitlines()[0]), argv)
    data = jaxmotion.mocap_dir(args.data)
    datasets = {
        "cmu": (data / "cmu16", "*.amc*", CMU_CLIPS_QUICK if args.quick else None),
        "bandai": (data / "bandai-walk", "*.bvh*", BANDAI_CLIPS_QUICK if args.quick else None),
    }
    all_rows, all_claims, timings, ranges_out = [], [], [], {}
    for name, (folder, pattern, limit) in datasets.items():
        motions = load_clips(folder, pattern, limit)
        steps = STEPS_QUICK if args.quick else STEPS if args.full else STEPS_DEFAULT
        table, ranges, timing = study(name, motions, args.out, steps)
        plot(args.out, name, table, ranges)
        all_rows += table
        timings.append(timing)
        ranges_out[name] = {k: v.tolist() for k, v in ranges.items()}
        for claim, report, ours in claims(table, ranges):
            all_claims.append(dict(dataset=name, claim=claim, report=report, ours=round(ours, 4)))
    _common.write_csv(args.out / "sweep.csv", all_rows)
    _common.write_csv(args.out / "claims.csv", all_claims)
    _common.write_csv(args.out / "timing.csv", timings)
    _common.write_json(args.out / "ranges.json", ranges_out)
    width = max(len(c["claim"]) for c in all_claims)
    print(f"{'dataset':<7}  {'claim':<{width}}  {'report':>11}  {'ours':>9}")
    for c in all_claims:
        print(f"{c['dataset']:<7}  {c['claim']:<{width}}  {c['report']:>11}  {c['ours']:>9.3f}")
    _write_summary(args.out, all_claims, timings, list(datasets), steps)
    for t in timings:
        print(
            f"{t['dataset']}: {t['clips']} clips, {t['frames']} frames, database {t['database_seconds']:.1f} s, "
            f"{t['configurations']} graphs in {t['sweep_seconds']:.1f} s ({t['ms_per_graph']:.1f} ms each)"
        )
    return all_claims


if __name__ == "__main__":
    _common.script(main)
