"""Motion graphs on the CMU walks: one graph (120 fps, window 40), and the report's whole sweep (30 fps, window 10).

`python -m benchmarks.graph [--quick]`. Given the distance matrices, one graph is the public path a user calls:
the transition candidates of one threshold configuration (`transition_mask`: local minima within thresholds),
the graph (`motion_graph`), its pruning to the largest strongly connected component (`prune`), its density and
average transition distance; each stage is also timed alone. The naive reference does the same with a
per-entry Python loop for the minima and networkx for the components, timed on a sample of rows and
extrapolated. The sweep (10 + 100 + 1000 configurations) is timed against one graph per configuration built
with the dense per-configuration path.
"""

import argparse
import time

import jax
import networkx as nx
import numpy as np

import jaxmotion
from benchmarks._timing import best_time, print_table

# The threshold study's protocol: CMU walks at 30 fps, windows of 10 frames. One graph is timed on the same walks
# at 120 fps, windows of 40 frames (the same 1/3 s): 3856 windows, the size issue #14 sets its target at.
RATE, WINDOW = 30.0, 10
ONE_GRAPH_RATE, ONE_GRAPH_WINDOW = 120.0, 40
NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def naive_candidates(s, clip, allowed, rows):
    """Per-entry loop: strictly below earlier neighbours, no larger than later ones, within the block."""
    w = s.shape[0]
    out = []
    for i in rows:
        for j in range(w):
            if not (allowed[i, j] and s[i, j] <= 1.0):
                continue
            ok = True
            for di, dj in NEIGHBOURS:
                a, b = i + di, j + dj
                if 0 <= a < w and 0 <= b < w and clip[a] == clip[i] and clip[b] == clip[j]:
                    before = di < 0 or (di == 0 and dj < 0)
                    if (before and not s[i, j] < s[a, b]) or (not before and not s[i, j] <= s[a, b]):
                        ok = False
                        break
            if ok:
                out.append((i, j))
    return out


def naive_graph(db, pairs):
    """Pieces by a loop over frames, networkx for the largest strongly connected component."""
    start = np.asarray(db.start)
    offsets = db.clip_offsets
    cuts = set(offsets[:-1].tolist())
    leave = [int(start[i]) for i, _ in pairs]
    arrive = [int(start[j]) + db.window for _, j in pairs]
    cuts |= set(leave) | set(arrive)
    g = nx.DiGraph()
    node_of, begin = {}, 0
    for f in range(1, int(offsets[-1]) + 1):
        if f in cuts or f == offsets[-1]:
            node_of[begin] = len(node_of)
            if begin not in offsets[:-1]:
                g.add_edge(node_of[begin] - 1, node_of[begin])
            begin = f
    ends = {v: k for k, v in enumerate(sorted(node_of))}
    for a, b in zip(leave, arrive, strict=True):
        g.add_edge(ends[max(x for x in node_of if x < a)], node_of[b])
    biggest = max(nx.strongly_connected_components(g), key=len)
    sub = g.subgraph(biggest)
    return 2 * sub.number_of_edges() / max(len(sub) * (len(sub) - 1), 1)


def database(paths, rate, window):
    """The clips of `paths` at `rate` fps, their distance matrices over windows of `window` frames."""
    motions = [jaxmotion.at_rate(jaxmotion.load(p), rate) for p in paths]
    start = time.perf_counter()
    db = jaxmotion.clip_database(motions, window=window).database
    db.point_cloud.block_until_ready()
    print(
        f"database: {len(motions)} clips at {rate:g} fps, window {window}, {db.clip.shape[0]} windows, "
        f"{time.perf_counter() - start:.1f} s"
    )
    return db


def hybrid_configuration(db, steps):
    """The report's configurations over `db`'s threshold ranges, and a hybrid one mid-range among them."""
    grid = jaxmotion.report_configurations(jaxmotion.threshold_ranges(db, steps))
    rows = list(zip(grid.metric, grid.point_cloud, grid.linear, grid.angular, strict=True))
    return grid, rows, rows[len(rows) - 1 - len(rows) // 3]


def one_graph_stages(db, tau):
    """Best times of one graph through the public API and of each of its stages alone, in seconds."""
    mask = jaxmotion.transition_mask(db, tau)
    graph = jaxmotion.motion_graph(db, mask)
    pruned, _ = jaxmotion.prune(graph)

    def one_graph():
        graph = jaxmotion.motion_graph(db, jaxmotion.transition_mask(db, tau))
        pruned, _ = jaxmotion.prune(graph)
        return jaxmotion.density(pruned), jaxmotion.average_transition_distance(pruned)

    # Many runs, over a few seconds each: a shared machine's best is what the code costs.
    timing = dict(repeats=20, min_seconds=1.0)
    return {
        "one graph": best_time(one_graph, **timing),
        "  transition_mask": best_time(lambda: jaxmotion.transition_mask(db, tau), **timing),
        "  motion_graph (mask to pairs, graph)": best_time(
            lambda: jaxmotion.motion_graph(db, mask), **timing
        ),
        "  prune": best_time(lambda: jaxmotion.prune(graph), **timing),
        "  density, average distance": best_time(
            lambda: (jaxmotion.density(pruned), jaxmotion.average_transition_distance(pruned)), **timing
        ),
    }


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.graph", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer clips and configurations")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    data = jaxmotion.mocap_dir()
    paths = sorted((data / "cmu16").glob("*.amc*"))[: 4 if args.quick else None]
    steps = 4 if args.quick else 10

    # --quick times one graph at the sweep's rate: its naive loop then covers every entry, not a sample.
    one_graph_layout = (RATE, WINDOW) if args.quick else (ONE_GRAPH_RATE, ONE_GRAPH_WINDOW)
    db = database(paths, *one_graph_layout)
    _, _, (metric, pc, lin, ang) = hybrid_configuration(db, steps)
    tau = jaxmotion.Thresholds(pc, lin, ang)
    stages = one_graph_stages(db, tau)
    ours = stages["one graph"]
    s = np.asarray(jaxmotion.normalised_distance(db.point_cloud, db.linear, db.angular, tau))
    clip, allowed = np.asarray(db.clip), np.asarray(db.allowed())
    sample = np.linspace(0, s.shape[0] - 1, 8 if args.quick else 24).astype(int)
    t0 = time.perf_counter()
    naive_candidates(s, clip, allowed, sample)
    naive_minima = (time.perf_counter() - t0) * s.shape[0] / sample.size
    pairs = naive_candidates(s, clip, allowed, range(s.shape[0])) if args.quick else None
    mask = np.asarray(jaxmotion.transition_mask(db, tau))
    if pairs is not None:
        assert sorted(pairs) == list(zip(*np.nonzero(mask), strict=True)), "the naive minima disagree"
    pairs = pairs if pairs is not None else list(zip(*np.nonzero(mask), strict=True))
    t0 = time.perf_counter()
    naive_density = naive_graph(db, pairs)
    naive = naive_minima + time.perf_counter() - t0
    pruned, _ = jaxmotion.prune(jaxmotion.motion_graph(db, mask))
    ours_density = jaxmotion.density(pruned)
    assert abs(naive_density - ours_density) < 1e-12, (naive_density, ours_density)
    print(
        f"\none graph ({metric}, thresholds {pc:.4f} m, {lin:.2f} kg m/s, {ang:.2f} kg m^2/s): "
        f"{int(mask.sum())} candidates, density {ours_density:.5f} (networkx agrees)"
    )
    print_table([("naive loop + networkx", naive), ("jaxmotion", ours)], reference="naive loop + networkx")
    print("\nits stages, each alone (best of runs, ms)")
    for name, seconds in stages.items():
        print(f"{name:<40}  {seconds * 1e3:8.2f}")

    print()
    db = db if args.quick else database(paths, RATE, WINDOW)
    grid, rows, _ = hybrid_configuration(db, steps)
    start = time.perf_counter()
    jaxmotion.sweep(db, grid.thresholds)
    sweep = time.perf_counter() - start
    sample = rows[:: max(len(rows) // 12, 1)]
    # The dense path compiled for this database first: the extrapolation is of its per-configuration cost.
    jaxmotion.transition_mask(db, jaxmotion.Thresholds(*sample[0][1:])).block_until_ready()
    start = time.perf_counter()
    for _, a, b, c in sample:
        graph = jaxmotion.motion_graph(db, jaxmotion.transition_mask(db, jaxmotion.Thresholds(a, b, c)))
        jaxmotion.prune(graph)
    per_config = (time.perf_counter() - start) / len(sample) * len(rows)
    print(f"\nsweep of {len(rows)} configurations (first call, compilation included)")
    print_table(
        [("dense graph per configuration", per_config), ("jaxmotion.sweep", sweep)],
        reference="dense graph per configuration",
    )


if __name__ == "__main__":
    main()
