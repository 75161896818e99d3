"""Motion synthesis from a motion graph of the CMU walks: the graph drawn, a random walk and walks that follow
three floor paths (Kovar's branch and bound, beside the greedy lookahead), blended as Kovar et al. do and
written as BVH, and an animated stick figure of the first path walk (GIF).

Protocol. The database of `threshold_study` (30 fps, windows of 10 frames); the hybrid metric at the middle of
each of its threshold ranges; the graph pruned to its largest strongly connected component. The random walk
is seeded (`--seed`). The paths: a quarter circle of 5 m radius then a straight line ("demo"), a full circle
of 3 m radius, and a zig-zag of 3 m legs at ±35 degrees. The turns of the first two are to the walker's right
(towards -z from +x): nine of the ten CMU walks veer that way (by 2-37 degrees), so the graph can turn right
but hardly left; the zig-zag needs both. Branch and bound compares walks of one second (30 frames) and keeps
their first 10 frames; greedy looks 3 edges ahead (on the demo's path by default, on all three with
`--full`). Deviation: distance of each root position to the
polyline. How tightly the graph can turn: the largest mean curvature of its cycles to each side
(`turning_limits`), beside what each path needs (its heading change over 1 m of arc).

Kovar et al. give no numbers for this; the issue's target is a mean deviation under 0.15 m and a maximum
under 0.5 m where the database can turn that tightly.
"""

import time

import numpy as np

import jaxmotion
from experiments import _common
from experiments.threshold_study import build_database, load_clips


def draw_graph(path, graph, pruning, names):
    """Clips as rows of nodes along their frames; continuations along a row, transitions as arcs."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch

    offsets = np.concatenate([[0], np.cumsum(graph.clip_frames)])
    fig, ax = plt.subplots(figsize=(11, 0.45 * len(names) + 1.5))
    local = lambda f, c: (f - offsets[c]) / 30.0
    for v in range(graph.num_nodes):
        c = graph.node_clip[v]
        ax.plot(
            [local(graph.node_start[v], c), local(graph.node_stop[v] - 1, c)],
            [c, c],
            lw=4,
            solid_capstyle="butt",
        )
    for e in np.flatnonzero(graph.edge_transition):
        u, v = graph.edge_src[e], graph.edge_dst[e]
        a = (local(graph.node_stop[u] - 1, graph.node_clip[u]), graph.node_clip[u])
        b = (local(graph.node_start[v], graph.node_clip[v]), graph.node_clip[v])
        ax.add_patch(
            FancyArrowPatch(
                a, b, connectionstyle="arc3,rad=0.25", arrowstyle="-|>", mutation_scale=6, lw=0.4, alpha=0.5
            )
        )
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("time in clip [s]")
    ax.set_title(
        f"motion graph (pruned): {graph.num_nodes} nodes, {graph.num_edges} edges, {graph.num_transitions} "
        f"transitions; pruning kept {pruning.frames_after}/{pruning.frames_before} frames"
    )
    return _common.savefig(fig, path)


def stick_gif(path, motion, frames, fps):
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    positions = np.asarray(jaxmotion.forward_kinematics(motion)[0])[frames]
    parents = motion.skeleton.parents
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    lines = [ax.plot([], [], [], "k-", lw=1.5)[0] for j in range(1, len(parents))]
    trail = ax.plot([], [], [], "r-", lw=0.8)[0]
    root = positions[:, 0]

    def update(t):
        p = positions[t]
        centre = root[t]
        for line, j in zip(lines, range(1, len(parents)), strict=True):
            q = p[[parents[j], j]]
            line.set_data(q[:, 0], q[:, 2])
            line.set_3d_properties(q[:, 1])
        trail.set_data(root[: t + 1, 0], root[: t + 1, 2])
        trail.set_3d_properties(np.zeros(t + 1))
        ax.set(xlim=(centre[0] - 1, centre[0] + 1), ylim=(centre[2] - 1, centre[2] + 1), zlim=(0, 2))
        return [*lines, trail]

    ax.set(xlabel="x", ylabel="z", zlabel="y")
    animation = FuncAnimation(fig, update, frames=len(frames), blit=False)
    animation.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def joint_jumps(synthesis):
    """Largest frame-to-frame joint displacement inside and outside the blended windows (metres)."""
    positions = np.asarray(jaxmotion.forward_kinematics(synthesis.motion)[0])
    jump = np.max(np.linalg.norm(np.diff(positions, axis=0), axis=-1), axis=-1)
    touches = synthesis.blended[1:] | synthesis.blended[:-1]
    return float(jump[touches].max()), float(jump[~touches].max())


def paths(quick: bool) -> dict[str, np.ndarray]:
    """The three floor paths (x, z), metres, each starting at the origin heading along +x."""
    arc = np.linspace(0, np.pi / 2, 30)
    curve = np.stack([5.0 * np.sin(arc), -5.0 * (1 - np.cos(arc))], axis=1)
    straight = curve[-1] + np.linspace(0, 1, 10)[1:, None] * np.array([0.0, -1.0 if quick else -4.0])
    turn = np.linspace(0, np.pi if quick else 2 * np.pi, 120)
    circle = np.stack([3.0 * np.sin(turn), -3.0 * (1 - np.cos(turn))], axis=1)
    legs = 2 if quick else 4
    corners = np.cumsum(
        [[0.0, 0.0]]
        + [3.0 * np.array([np.cos(a), np.sin(a)]) for a in np.radians([-35.0, 35.0] * legs)[:legs]],
        axis=0,
    )
    zigzag = np.concatenate(
        [np.linspace(a, b, 15, endpoint=False) for a, b in zip(corners[:-1], corners[1:], strict=True)]
        + [corners[-1:]]
    )
    return {"demo": np.concatenate([curve, straight]), "circle": circle, "zigzag": zigzag}


def deviation(path, root):
    """Mean, largest and root-mean-square distance of each root position to the polyline (dense samples)."""
    dense = np.concatenate([np.linspace(a, b, 50) for a, b in zip(path[:-1], path[1:], strict=True)])
    distance = np.min(np.linalg.norm(root[:, None] - dense[None], axis=-1), axis=1)
    return float(distance.mean()), float(distance.max()), float(np.sqrt(np.mean(distance**2)))


def needed_curvature(path, span=1.0):
    """The largest heading change per metre over `span` metres of the path, to the right and to the left.

    Positive is a right turn (from +x towards -z), as in `jaxmotion.TurningLimits`.
    """
    step = np.diff(path, axis=0)
    length = np.linalg.norm(step, axis=1)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    s = np.concatenate([[0.0], np.cumsum(length)])[:-1] + length / 2
    if s[-1] <= span:
        change = np.array([heading[-1] - heading[0]])
    else:
        change = np.interp(s + span, s, heading)[s + span <= s[-1]] - heading[s + span <= s[-1]]
    # The heading angle atan2(z, x) falls on a right turn.
    return float(max(-change.min(), 0.0) / span), float(max(change.max(), 0.0) / span)


def walk_row(name, walk, graph, out, bvh_folder):
    """The walk's size and smoothness; written as BVH and read back if `bvh_folder` is given."""
    inside, outside = joint_jumps(out)
    row = dict(
        walk=name,
        edges=int(walk.edges.size),
        transitions=int(graph.edge_transition[walk.edges].sum()),
        frames=out.motion.num_frames,
        seconds=out.motion.num_frames / out.motion.frame_rate,
        max_joint_step_blended_m=inside,
        max_joint_step_unblended_m=outside,
    )
    if bvh_folder is not None:
        back = jaxmotion.load(
            jaxmotion.write_bvh(bvh_folder / f"{name}.bvh", out.motion), fold_static_root=False
        )
        row["bvh_reloaded_frames"] = back.num_frames
    return row


def draw_paths(path, searched, limits):
    """The three paths on the floor with both searches' root trajectories."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(searched), figsize=(5 * len(searched), 5))
    for ax, (name, methods) in zip(np.atleast_1d(axes), searched.items(), strict=True):
        line, _, _ = methods["branch_and_bound"]
        ax.plot(line[:, 0], line[:, 1], "k--", lw=1.5, label="path")
        for method, style in (("branch_and_bound", "C0-"), ("greedy", "C1-")):
            if method not in methods:
                continue
            _, root, out = methods[method]
            mean, largest, _ = deviation(line, root)
            ax.plot(
                root[:, 0],
                root[:, 1],
                style,
                lw=1,
                label=f"{method.replace('_', ' ')}: {mean:.2f} / {largest:.2f} m",
            )
            ax.plot(root[out.blended, 0], root[out.blended, 1], ".", ms=1.5, color="r")
        ax.set(xlabel="x [m]", ylabel="z [m]", aspect="equal", title=f"{name} (mean / max deviation)")
        ax.legend(fontsize=8)
    fig.suptitle(
        f"root on the floor (red: blended frames); the graph sustains turns of radius {limits.right_radius:.1f} m "
        f"right, {limits.left_radius:.1f} m left"
    )
    return _common.savefig(fig, path)


def write_summary(out, rows, limits, clips):
    """The study's section of the results page."""
    table = [
        {
            "path": r["path"],
            "method": r["method"].replace("_", " "),
            "mean dev. [m]": round(r["mean_deviation_m"], 3),
            "max dev. [m]": round(r["max_deviation_m"], 3),
            "end miss [m]": round(r["end_miss_m"], 2),
            "needs R / L [rad/m]": f"{r['needs_right_rad_per_m']:.2f} / {r['needs_left_rad_per_m']:.2f}",
            "turnable": "yes" if r["turnable"] else "no",
            "target met": "yes" if r["mean_deviation_m"] < 0.15 and r["max_deviation_m"] < 0.5 else "no",
            "time [s]": round(r["search_s"], 1),
        }
        for r in rows
        if "path" in r
    ]
    smooth = [
        {
            k: r[k]
            for k in (
                "walk",
                "transitions",
                "seconds",
                "max_joint_step_blended_m",
                "max_joint_step_unblended_m",
            )
        }
        for r in rows
    ]
    return _common.write_summary(
        out,
        "Motion synthesis: walks that follow a path (Kovar's branch and bound)",
        [
            f"The hybrid-metric motion graph of {clips} CMU walks (pruned to its largest strongly connected "
            "component), a seeded random walk and walks along three floor paths (a quarter circle of 5 m radius "
            "then a straight line, a circle of 3 m radius, a zig-zag of 3 m legs at ±35°), found by Kovar's "
            "branch and bound (`follow_path`'s default: walks of 30 frames compared, their first 10 kept) beside "
            "the greedy 3-edge lookahead, blended over each transition as Kovar et al. do and written as BVH "
            "(`*_branch_and_bound.bvh`, `random.bvh`, read back by `load`).",
            "![paths](paths_floor.png) ![motion graph](graph.png) ![path walk](path_walk.gif)",
            f"The graph's cycles sustain turns of radius {limits.right_radius:.2f} m to the right and "
            f"{limits.left_radius:.2f} m to the left (largest mean curvature {limits.right_curvature:.3f} and "
            f"{limits.left_curvature:.3f} rad/m, `turning_limits`); a path is *turnable* when its sharpest "
            "heading change per metre (over 1 m of arc) is within both.",
            _common.markdown_table(table),
            "Kovar et al. (2002) give no deviation figures; the target (issue 20) is a mean deviation < 0.15 m "
            "and a maximum < 0.5 m where the database can turn that tightly. Where a path needs sharper turns "
            "than any cycle of the graph sustains, no walk can follow it and the deviation measures the graph, "
            "not the search. Times on a shared 2-core CPU.",
            "Blends against the clips (largest joint step per frame inside blends against elsewhere):",
            _common.markdown_table(smooth),
            "Table: [walks.csv](walks.csv).",
        ],
    )


def main(argv=None):
    args = _common.parse(_common.parser("synthesis_demo", __doc__.splitlines()[0]), argv)
    data = jaxmotion.mocap_dir(args.data)
    motions = load_clips(data / "cmu16", "*.amc*", 4 if args.quick else None)
    source, db = build_database(motions)
    ranges = jaxmotion.threshold_ranges(db, 3)
    tau = jaxmotion.Thresholds(*(float(ranges[k][1]) for k in ("point_cloud", "linear", "angular")))
    graph, pruning = jaxmotion.prune(jaxmotion.motion_graph(db, jaxmotion.transition_mask(db, tau)))
    draw_graph(args.out / "graph.png", graph, pruning, [m.name for m in motions])

    random = jaxmotion.random_walk(graph, steps=40 if args.quick else 150, seed=args.seed)
    syntheses = {"random": jaxmotion.synthesize(source, db, graph, random)}
    rows = [walk_row("random", random, graph, syntheses["random"], args.out)]
    tables = jaxmotion.edge_trajectories(graph, db, source)
    limits = jaxmotion.turning_limits(graph, tables)
    searched = {}
    for name, path in _common.progress(paths(args.quick).items(), desc="paths", total=3):
        need_right, need_left = needed_curvature(path)
        # The greedy search is the slower one (out-degree ** 3 continuations per edge): beside the branch and
        # bound on the demo's path by default, on all three with --full.
        methods = ("branch_and_bound", "greedy") if args.full or name == "demo" else ("branch_and_bound",)
        for method in methods:
            start = time.perf_counter()
            if method == "greedy":
                walk = jaxmotion.follow_path(graph, db, source, path, start=0, method="greedy", horizon=3)
                extra = {}
            else:
                found = jaxmotion.branch_and_bound_walk(graph, db, source, path, start=0, horizon=30, keep=10)
                walk = found.walk
                extra = dict(
                    searches=found.searches, optimal_searches=found.optimal, expansions=found.expansions
                )
            seconds = time.perf_counter() - start
            out = jaxmotion.synthesize(source, db, graph, walk)
            key = f"{name}_{method}"
            syntheses[key] = out
            root = np.asarray(out.motion.root_translation)[:, [0, 2]]
            mean, largest, rms = deviation(path, root)
            row = walk_row(key, walk, graph, out, args.out if method == "branch_and_bound" else None)
            row.update(
                path=name,
                method=method,
                path_length_m=float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))),
                mean_deviation_m=mean,
                max_deviation_m=largest,
                rms_deviation_m=rms,
                end_miss_m=float(np.linalg.norm(root[-1] - path[-1])),
                search_s=seconds,
                needs_right_rad_per_m=need_right,
                needs_left_rad_per_m=need_left,
                graph_right_rad_per_m=limits.right_curvature,
                graph_left_rad_per_m=limits.left_curvature,
                turnable=bool(need_right <= limits.right_curvature and need_left <= limits.left_curvature),
                **extra,
            )
            rows.append(row)
            searched.setdefault(name, {})[method] = (path, root, out)
    columns = dict.fromkeys(k for r in rows for k in r)
    _common.write_csv(args.out / "walks.csv", [{**columns, **r} for r in rows])
    draw_paths(args.out / "paths_floor.png", searched, limits)

    motion = syntheses["demo_branch_and_bound"].motion
    # The GIF's matplotlib frames are much of this study's time: 8 s of the walk by default, 20 s with --full.
    frames = np.arange(0, motion.num_frames, 2)[: 60 if args.quick else 300 if args.full else 120]
    stick_gif(args.out / "path_walk.gif", motion, frames, fps=15)
    write_summary(args.out, rows, limits, len(motions))
    for r in rows:
        print(
            f"{r['walk']}: {r['edges']} edges ({r['transitions']} transitions), {r['seconds']:.1f} s; largest joint "
            f"step {r['max_joint_step_blended_m']:.4f} m in blends, {r['max_joint_step_unblended_m']:.4f} m "
            f"elsewhere"
            + (
                f"; deviation mean {r['mean_deviation_m']:.3f} m, max {r['max_deviation_m']:.3f} m, end "
                f"{r['end_miss_m']:.2f} m off ({r['search_s']:.1f} s)"
                if "path" in r
                else ""
            )
        )
    return rows


if __name__ == "__main__":
    _common.script(main)
