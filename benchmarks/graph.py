"""Motion graphs on the CMU walks (30 fps, window 10): one graph, and the report's whole sweep.

`python -m benchmarks.graph [--quick]`. Given the distance matrices, one graph is: the transition candidates of
one threshold configuration (local minima within thresholds), the graph, its pruning to the largest strongly
connected component, its density and average transition distance. The naive reference does the same with a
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

# The threshold study's protocol: CMU walks at 30 fps, windows of 10 frames.
RATE, WINDOW = 30.0, 10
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


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.graph", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer clips and configurations")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    data = jaxmotion.mocap_dir()
    paths = sorted((data / "cmu16").glob("*.amc*"))[: 4 if args.quick else None]
    motions = [jaxmotion.at_rate(jaxmotion.load(p), RATE) for p in paths]
    start = time.perf_counter()
    db = jaxmotion.clip_database(motions, window=WINDOW).database
    db.point_cloud.block_until_ready()
    print(f"database: {len(motions)} clips, {db.clip.shape[0]} windows, {time.perf_counter() - start:.1f} s")
    grid = jaxmotion.report_configurations(jaxmotion.threshold_ranges(db, 4 if args.quick else 10))
    rows = list(zip(grid.metric, grid.point_cloud, grid.linear, grid.angular, strict=True))
    metric, pc, lin, ang = rows[len(rows) - 1 - len(rows) // 3]  # a hybrid configuration mid-range
    tau = jaxmotion.Thresholds(pc, lin, ang)
    mask_fn = jax.jit(jaxmotion.transition_mask)

    def one_graph():
        graph = jaxmotion.motion_graph(db, mask_fn(db, tau))
        pruned, _ = jaxmotion.prune(graph)
        return jaxmotion.density(pruned), jaxmotion.average_transition_distance(pruned)

    ours = best_time(one_graph)
    s = np.asarray(jaxmotion.normalised_distance(db.point_cloud, db.linear, db.angular, tau))
    clip, allowed = np.asarray(db.clip), np.asarray(db.allowed())
    sample = np.linspace(0, s.shape[0] - 1, 8 if args.quick else 24).astype(int)
    t0 = time.perf_counter()
    naive_candidates(s, clip, allowed, sample)
    naive_minima = (time.perf_counter() - t0) * s.shape[0] / sample.size
    pairs = naive_candidates(s, clip, allowed, range(s.shape[0])) if args.quick else None
    mask = np.asarray(mask_fn(db, tau))
    pairs = pairs if pairs is not None else list(zip(*np.nonzero(mask), strict=True))
    t0 = time.perf_counter()
    naive_density = naive_graph(db, pairs)
    naive = naive_minima + time.perf_counter() - t0
    ours_density, _ = one_graph()
    assert abs(naive_density - ours_density) < 1e-12, (naive_density, ours_density)
    print(
        f"\none graph ({metric}, thresholds {pc:.4f} m, {lin:.2f} kg m/s, {ang:.2f} kg m^2/s): "
        f"{int(mask.sum())} candidates, density {ours_density:.5f} (networkx agrees)"
    )
    print_table([("naive loop + networkx", naive), ("jaxmotion", ours)], reference="naive loop + networkx")

    start = time.perf_counter()
    jaxmotion.sweep(db, grid.thresholds)
    sweep = time.perf_counter() - start
    sample = rows[:: max(len(rows) // 12, 1)]
    start = time.perf_counter()
    for _, a, b, c in sample:
        graph = jaxmotion.motion_graph(db, mask_fn(db, jaxmotion.Thresholds(a, b, c)))
        jaxmotion.prune(graph)
    per_config = (time.perf_counter() - start) / len(sample) * len(rows)
    print(f"\nsweep of {len(rows)} configurations (first call, compilation included)")
    print_table(
        [("dense graph per configuration", per_config), ("jaxmotion.sweep", sweep)],
        reference="dense graph per configuration",
    )


if __name__ == "__main__":
    main()
