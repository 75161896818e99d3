"""Motion synthesis from a motion graph of the CMU walks: the graph drawn, a random walk and a path-following
walk blended as Kovar et al. do and written as BVH, and an animated stick figure of the path walk (GIF).

Protocol. The database of `threshold_study` (30 fps, windows of 10 frames); the hybrid metric at the middle of
each of its threshold ranges; the graph pruned to its largest strongly connected component. The random walk
is seeded (`--seed`); the path walk follows a quarter circle of 5 m radius then a straight line on the floor.
The turn is to the walker's right (towards -z from +x): nine of the ten CMU walks veer that way (by 2-37
degrees), so the graph can turn right but hardly left.
"""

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


def main(argv=None):
    args = _common.parse(_common.parser("synthesis_demo", __doc__.splitlines()[0]), argv)
    data = jaxmotion.mocap_dir(args.data)
    motions = load_clips(data / "cmu16", "*.amc*", 4 if args.quick else None)
    source, db = build_database(motions)
    ranges = jaxmotion.threshold_ranges(db, 3)
    tau = jaxmotion.Thresholds(*(float(ranges[k][1]) for k in ("point_cloud", "linear", "angular")))
    graph, pruning = jaxmotion.prune(jaxmotion.motion_graph(db, jaxmotion.transition_mask(db, tau)))
    draw_graph(args.out / "graph.png", graph, pruning, [m.name for m in motions])

    rows = []
    random = jaxmotion.random_walk(graph, steps=40 if args.quick else 150, seed=args.seed)
    arc = np.linspace(0, np.pi / 2, 30)
    radius = 5.0
    curve = np.stack([radius * np.sin(arc), -radius * (1 - np.cos(arc))], axis=1)
    straight = curve[-1] + np.linspace(0, 1, 10)[1:, None] * np.array([0.0, -1.0 if args.quick else -4.0])
    path = np.concatenate([curve, straight])
    walks = {"random": random, "path": jaxmotion.follow_path(graph, db, source, path, start=0, horizon=3)}
    syntheses = {}
    for name, walk in _common.progress(walks.items(), desc="synthesis", total=len(walks)):
        out = jaxmotion.synthesize(source, db, graph, walk)
        syntheses[name] = out
        bvh = jaxmotion.write_bvh(args.out / f"{name}_walk.bvh", out.motion)
        back = jaxmotion.load(bvh, fold_static_root=False)
        inside, outside = joint_jumps(out)
        root = np.asarray(out.motion.root_translation)[:, [0, 2]]
        row = dict(
            walk=name,
            edges=int(walk.edges.size),
            transitions=int(graph.edge_transition[walk.edges].sum()),
            frames=out.motion.num_frames,
            seconds=out.motion.num_frames / out.motion.frame_rate,
            reloaded_frames=back.num_frames,
            max_joint_step_blended_m=inside,
            max_joint_step_unblended_m=outside,
            path_deviation_rms_m=float("nan"),
        )
        if name == "path":
            # Distance of each root position to the polyline path (dense samples of it).
            dense = np.concatenate([np.linspace(a, b, 50) for a, b in zip(path[:-1], path[1:], strict=True)])
            dist = np.min(np.linalg.norm(root[:, None] - dense[None], axis=-1), axis=1)
            row["path_deviation_rms_m"] = float(np.sqrt(np.mean(dist**2)))
        rows.append(row)
    _common.write_csv(args.out / "walks.csv", rows)

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(path[:, 0], path[:, 1], "k--", label="path")
    for name, out in syntheses.items():
        root = np.asarray(out.motion.root_translation)
        ax.plot(root[:, 0], root[:, 2], label=f"{name} walk")
        ax.plot(root[out.blended, 0], root[out.blended, 2], ".", ms=2, color="r")
    ax.set(xlabel="x [m]", ylabel="z [m]", aspect="equal", title="root on the floor (red: blended frames)")
    ax.legend()
    _common.savefig(fig, args.out / "walks_floor.png")

    motion = syntheses["path"].motion
    # The GIF's matplotlib frames are most of this study's time: 8 s of the walk by default, 20 s with --full.
    frames = np.arange(0, motion.num_frames, 2)[: 60 if args.quick else 300 if args.full else 120]
    stick_gif(args.out / "path_walk.gif", motion, frames, fps=15)
    _common.write_summary(
        args.out,
        "Synthesis: a motion graph of the CMU walks, a random walk and a path walk",
        [
            f"The hybrid-metric motion graph of {len(motions)} CMU walks (pruned to its largest strongly "
            "connected component), a seeded random walk and a walk steered along a quarter circle of 5 m "
            "radius then a straight line, blended over each transition as Kovar et al. do and written as BVH "
            "(`random_walk.bvh`, `path_walk.bvh`, read back by `load`). There is no paper figure to match: "
            "the check is that blends are no rougher than the clips themselves (largest joint step per "
            "frame inside blends against elsewhere) and how closely the root follows the path.",
            "![motion graph](graph.png) ![root on the floor](walks_floor.png) ![path walk](path_walk.gif)",
            _common.markdown_table(
                [
                    {
                        k: r[k]
                        for k in (
                            "walk",
                            "edges",
                            "transitions",
                            "seconds",
                            "max_joint_step_blended_m",
                            "max_joint_step_unblended_m",
                            "path_deviation_rms_m",
                        )
                    }
                    for r in rows
                ]
            ),
            "The path walk turns right: nine of the ten CMU walks veer that way, so the graph can turn right "
            "but hardly left, and the root strays from a tighter path. Table: [walks.csv](walks.csv).",
        ],
    )
    for r in rows:
        print(
            f"{r['walk']}: {r['edges']} edges ({r['transitions']} transitions), {r['seconds']:.1f} s, BVH reloads "
            f"{r['reloaded_frames']} frames; largest joint step {r['max_joint_step_blended_m']:.4f} m in blends, "
            f"{r['max_joint_step_unblended_m']:.4f} m elsewhere; path deviation {r['path_deviation_rms_m']:.3f} m"
        )
    return rows


if __name__ == "__main__":
    _common.script(main)
