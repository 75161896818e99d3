"""Candidate transitions worth costing, and their costs blended as played; equal-count selections."""

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._alignment import Alignment
from .._body import BodyModel
from .._kinematics import forward_kinematics
from .._momentum import momentum as body_momentum
from .._motion import Motion
from .._synthesis import blend_frames, ease_weights
from .._transitions import TransitionDatabase, local_minima
from ._cost import TransitionCost, TransitionWindow, foot_contacts, transition_cost


def nearest_candidates(
    distances: Sequence[Float[ArrayLike, "rows cols"]],
    valid: Bool[ArrayLike, "rows cols"],
    *,
    per_row: int,
) -> tuple[Int[np.ndarray, " n"], Int[np.ndarray, " n"]]:
    """For each row, the `per_row` valid columns nearest under each of several distances, pooled.

    The candidates worth blending and costing for a fit: the transitions that metrics of a family (say the
    point cloud on all joints, on the legs, on the upper body, and the momenta) would choose, instead of every
    pair of windows.

    **Arguments:**

    - `distances`: the metrics' matrices, one shape.
    - `valid`: which entries may be chosen.
    - `per_row`: columns kept per row and metric (rows with fewer valid columns keep them all).

    **Returns:**

    `(rows, cols)`: numpy indices of the pooled candidates, each once, in row-major order.
    """
    valid = np.asarray(valid)
    if not isinstance(per_row, int) or per_row < 1:
        raise ValueError(f"per_row must be a positive int, got {per_row!r}")
    chosen = np.zeros(valid.shape, bool)
    for d in distances:
        d = np.where(valid, np.asarray(d), np.inf)
        if d.shape != valid.shape:
            raise ValueError(f"distances must have the shape of valid {valid.shape}, got {d.shape}")
        keep = min(per_row, d.shape[1])
        nearest = np.argpartition(d, keep - 1, axis=1)[:, :keep]
        np.put_along_axis(chosen, nearest, True, axis=1)
    return np.nonzero(chosen & valid)


def top_transitions(
    database: TransitionDatabase,
    distance: Float[ArrayLike, "w w"],
    *,
    count: int,
    where: Bool[ArrayLike, "w w"] | None = None,
) -> Bool[np.ndarray, "w w"]:
    """Exactly `count` transitions of a metric, by rank: the nearest of its local minima.

    Kovar's rule keeps the local minima of the distance (within each clip pair's block) below a threshold;
    taking the `count` smallest of them is that rule at the threshold that keeps `count`, so metrics can be
    compared at exactly the same number of transitions. Only `costable_pairs` (and `where`) compete.

    **Arguments:**

    - `database`: the windows' `TransitionDatabase` (clips, allowed pairs).
    - `distance`: the metric's `(w, w)` distances between its windows.
    - `count`: how many transitions to keep.
    - `where`: further pairs allowed (say the test clips' block, or momentum gates); default all.

    **Returns:**

    A numpy `(w, w)` mask of `count` transitions (fewer only if fewer candidates exist; ties by position).
    """
    d = np.asarray(distance)
    w = database.start.shape[0]
    if d.shape != (w, w):
        raise ValueError(f"distance must have shape ({w}, {w}), got {d.shape}")
    if not isinstance(count, int) or count < 0:
        raise ValueError(f"count must be a non-negative int, got {count!r}")
    candidates = np.asarray(local_minima(d, rows=database.clip, cols=database.clip)) & costable_pairs(
        database
    )
    if where is not None:
        candidates &= np.asarray(where)
    order = np.argsort(np.where(candidates, d, np.inf), axis=None, kind="stable")[:count]
    mask = np.zeros(d.size, bool)
    mask[order[candidates.reshape(-1)[order]]] = True
    return mask.reshape(d.shape)


def costable_pairs(database: TransitionDatabase) -> Bool[np.ndarray, "w w"]:
    """The transitions `candidate_costs` can measure: allowed, with a recorded frame on both sides of the blend.

    The cost spans the frame before the blend and the frame after it, so the clip left needs a frame after
    window `i` (the motion the transition replaces) and the clip arrived in a frame before window `j`.

    **Arguments:**

    - `database`: the `TransitionDatabase`.

    **Returns:**

    A numpy boolean mask, `(w, w)`.
    """
    clip = np.asarray(database.clip)
    local = np.asarray(database.start) - database.clip_offsets[clip]
    frames = np.asarray(database.clip_frames)[clip]
    after = local + database.window <= frames - 1
    before = local >= 1
    return np.asarray(_allowed(database)) & after[:, None] & before[None, :]


# One compilation instead of a dozen eager operations, each compiled for its shape.
_allowed = eqx.filter_jit(TransitionDatabase.allowed)


@functools.partial(jax.jit, static_argnums=0)
def _span_weights(window: int) -> Float[Array, " span"]:
    """The weight of A over a transition's span: 1 on the frame before the blend, `ease_weights`, 0 after."""
    return jnp.concatenate([jnp.ones(1), ease_weights(window), jnp.zeros(1)])


@functools.partial(jax.jit, static_argnames=("frame_rate",))
def _blend_measures(skeleton, body, a, b, alpha, floor, *, frame_rate):
    """Joint positions and whole-body momenta of a batch of blends (`blend_frames` of two spans each)."""

    def one(a, b, alpha, floor):
        n = alpha.shape[0]
        rotations, root, translations = (
            None if x is None else jnp.concatenate([x, y]) for x, y in zip(a, b, strict=True)
        )
        frames = jnp.arange(n)
        played = blend_frames(
            rotations, root, translations, frames, frames + n, alpha, Alignment.identity((n,)), floor
        )
        motion = Motion(skeleton, *played[:2], frame_rate, played[2])
        m = body_momentum(motion, body)
        return forward_kinematics(motion)[0], m.linear, m.angular

    return jax.vmap(one)(a, b, alpha, floor)


@functools.partial(jax.jit, static_argnames=("dt", "feet"))
def _window_costs(played, own_a, own_b, floor, alpha, *, dt, feet, mass):
    """`transition_cost` of a batch of transitions; B's own frames are moved as the blend moves them."""

    def one(played, own_a, own_b, floor):
        b = TransitionWindow(floor.apply(own_b[0]), floor.rotate(own_b[1]), floor.rotate(own_b[2]), own_b[3])
        # The played motion's contacts are not measured: transition_cost blends those of A and B.
        return transition_cost(
            TransitionWindow(*played, own_a[3]),
            TransitionWindow(*own_a),
            b,
            alpha=alpha,
            dt=dt,
            feet=feet,
            mass=mass,
        )

    return jax.vmap(one)(played, own_a, own_b, floor)


def candidate_costs(
    motion: Motion,
    database: TransitionDatabase,
    *,
    pairs: tuple[Int[np.ndarray, " n"], Int[np.ndarray, " n"]],
    feet: tuple[int, ...],
    body: BodyModel,
    batch_size: int = 256,
    blend: int | None = None,
) -> tuple[TransitionCost, Bool[np.ndarray, " n"]]:
    """The `transition_cost` of candidate transitions `(i, j)` between database windows, blended as played.

    Each transition `(i, j)` is blended as `synthesize` plays it (`blend_frames`: B moved by the database's
    floor alignment, root positions linear, rotations slerped, weights `ease_weights`), over the `k + 2`
    frames from the one before window `i` to the one after window `j`. The played motion is compared with A's
    own frames and with B's moved frames over the same span, each put through the same blend, forward
    kinematics and `momentum` as the played one, so edge effects of the differences cancel.

    Each window's own span is measured once and only the pairs asked for are blended. Batches of
    `batch_size` pairs are gathered on the host and costed by one compiled, vmapped function whose shapes do
    not depend on the clips or on the number of pairs: every call with one skeleton, window and batch size
    reuses one compilation.

    **Arguments:**

    - `motion`: the clips of the database, concatenated (`concatenate`).
    - `database`: their `TransitionDatabase`.
    - `pairs`: `(i, j)`, numpy int arrays of the windows left and arrived on.
    - `feet`: indices of the foot joints (ankles and toes, say).
    - `body`: the `BodyModel` of the skeleton (momentum, and the body mass).
    - `batch_size`: pairs costed per call (memory grows linearly with it).
    - `blend`: frames of the blend, `1 .. window` (default the window, Kovar's choice). A shorter blend
        `ℓ` is centred in the windows: it blends A's frames `i + o .. i + o + ℓ - 1` into B's
        `j + o .. j + o + ℓ - 1`, `o = (window - ℓ) // 2`, with `ease_weights(ℓ)`, and is costed over its
        own `ℓ + 2` frames (the transitions that exist are the same, `costable_pairs`).

    **Returns:**

    `(costs, valid)`: a `TransitionCost` of `(n,)` arrays, and which transitions exist (`costable_pairs`).
    The costs of the others are those of clamped spans, finite but meaningless.
    """
    if motion.num_frames != sum(database.clip_frames):
        raise ValueError(f"motion has {motion.num_frames} frames, the database {sum(database.clip_frames)}")
    ii, jj = (np.asarray(x).reshape(-1) for x in pairs)
    if ii.shape != jj.shape:
        raise ValueError(f"pairs must be two index arrays of one size, got {ii.shape} and {jj.shape}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    w = database.start.shape[0]
    if ii.size and (min(ii.min(), jj.min()) < 0 or max(ii.max(), jj.max()) >= w):
        raise ValueError(f"pairs must index the database's {w} windows")
    window = database.window
    k = window if blend is None else blend
    if not isinstance(k, int) or not 1 <= k <= window:
        raise ValueError(f"blend must be an int in 1 .. window ({window}), got {blend!r}")
    positions, _ = forward_kinematics(motion)
    dt = 1.0 / motion.frame_rate
    contact = np.asarray(
        foot_contacts(positions, feet=tuple(feet), dt=dt, clip_frames=tuple(database.clip_frames))
    )
    valid = costable_pairs(database)[ii, jj]
    # Out-of-clip spans are clamped to real frames and dropped through `valid`.
    spans = np.clip(
        np.asarray(database.start)[:, None] + (window - k) // 2 + np.arange(-1, k + 1)[None, :],
        0,
        motion.num_frames - 1,
    )
    source = tuple(
        None if x is None else np.asarray(x)
        for x in (motion.rotations, motion.root_translation, motion.joint_translations)
    )

    def pad(first, size):
        # Batches are padded by repeating their last entry, so that one compiled shape serves every call.
        return np.minimum(np.arange(first, first + batch_size), size - 1)

    def measure(fa, fb, alpha, floor):
        return _blend_measures(
            motion.skeleton,
            body,
            tuple(None if x is None else x[fa] for x in source),
            tuple(None if x is None else x[fb] for x in source),
            np.broadcast_to(alpha, (batch_size, k + 2)),
            jax.tree.map(lambda x: np.broadcast_to(x[:, None], (batch_size, k + 2)), floor),
            frame_rate=motion.frame_rate,
        )

    # Each window's own span goes through the same blend (with itself, weight 1), kinematics and momentum as
    # the played transitions, so that edge effects of the differences cancel.
    still = Alignment.identity((batch_size,))
    own = [measure(spans[pad(s, w)], spans[pad(s, w)], 1.0, still) for s in range(0, w, batch_size)]
    own = [np.concatenate([np.asarray(x) for x in column])[:w] for column in zip(*own, strict=True)]
    own.append(contact[spans])
    alpha = np.asarray(_span_weights(k))
    floor = jax.tree.map(np.asarray, database.alignment)[ii, jj]
    pieces = []
    for s in range(0, ii.size, batch_size):
        index = pad(s, ii.size)
        played = measure(spans[ii[index]], spans[jj[index]], alpha, floor[index])
        out = _window_costs(
            played,
            tuple(x[ii[index]] for x in own),
            tuple(x[jj[index]] for x in own),
            floor[index],
            alpha,
            dt=dt,
            feet=tuple(feet),
            mass=body.total_mass,
        )
        count = min(batch_size, ii.size - s)
        pieces.append(jax.tree.map(lambda x, n=count: np.asarray(x)[:n], out))
    if not pieces:
        empty = jnp.zeros(0)
        return TransitionCost(empty, empty, empty, empty), valid
    return jax.tree.map(lambda *x: jnp.asarray(np.concatenate(x)), *pieces), valid
