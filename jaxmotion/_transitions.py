"""Transition candidates: local minima of frame-distance matrices under thresholds (Kovar et al. 2002).

The database is indexed by *windows*: window `w` starts at frame `start[w]` of the concatenated clips and covers
`window` frames of clip `clip[w]`. Entry `[i, j]` of each matrix compares window `i` (the frames a transition
leaves) with window `j` (the frames it arrives on). A transition `(i, j)` plays clip A up to frame `start[i] - 1`,
blends A's frames `start[i] .. start[i] + window - 1` into B's frames `start[j] .. start[j] + window - 1`, and
continues with B from frame `start[j] + window`.

The three metrics of Di Domenico's report are one rule with different thresholds: with `d_k` the point-cloud,
linear-momentum and angular-momentum distances and `tau_k` their thresholds (infinite for a metric that is not
used), the normalised distance is `s = max_k d_k / tau_k`, and the candidates are the local minima of `s` with
`s <= 1`. For the point-cloud metric alone these are Kovar's local minima of the point-cloud distance below the
threshold; the momentum metric uses the linear and angular thresholds; the hybrid metric all three.
"""

import functools
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._alignment import Alignment
from ._distances import check_weights, momentum_distance, point_cloud_distance
from ._momentum import Momentum

METRICS = ("point_cloud", "momentum", "hybrid")

# Offsets of the 8 neighbours that come before an entry in row-major order: a tie with one of them is broken in
# their favour, so a pair of equal adjacent minima yields one candidate, not two.
_BEFORE = ((-1, -1), (-1, 0), (-1, 1), (0, -1))
_AFTER = ((1, 1), (1, 0), (1, -1), (0, 1))


def _same_block(segments: Int[Array, " n"] | None, n: int, shift: int) -> Bool[Array, " n"]:
    """Whether entry `k + shift` exists and lies in the same block as entry `k`."""
    index = jnp.arange(n)
    inside = (index + shift >= 0) & (index + shift < n)
    if segments is None:
        return inside
    neighbour = segments[jnp.clip(index + shift, 0, n - 1)]
    return inside & (neighbour == segments)


def _minima(
    bordered: Float[Array, "_rows _cols"],
    row_ok: dict[int, Bool[Array, " _n"]],
    col_ok: dict[int, Bool[Array, " _m"]],
) -> Bool[Array, "_n _m"]:
    """The tie rule of `local_minima` at the entries `bordered[1:-1, 1:-1]`, whose neighbours beyond them are
    the one-entry border. `bordered` holds no NaN (`_without_nan`).

    `row_ok[d]`, `col_ok[d]` (`d` = -1 or 1): whether the row (column) `d` away from each entry's is one it
    is compared with; a border entry's value is read only where it is not, so any value will do there.
    """
    # A neighbour not compared reads as +inf, and each row is reduced once to the least of each entry and its
    # left and right: the neighbours before an entry (`_BEFORE`) are then the row above's least and the entry
    # on its left, those after it (`_AFTER`) the row below's least and the entry on its right, so an entry
    # takes four minima and two comparisons, not eight comparisons and eight masks (1.4x faster). A -inf
    # neighbour (a NaN one, `_without_nan`) makes its minimum -inf, which fails the comparison.
    centre = bordered[1:-1, 1:-1]
    left = jnp.where(col_ok[-1][None, :], bordered[:, :-2], jnp.inf)
    right = jnp.where(col_ok[1][None, :], bordered[:, 2:], jnp.inf)
    across = jnp.minimum(jnp.minimum(left, bordered[:, 1:-1]), right)
    before = jnp.minimum(jnp.where(row_ok[-1][:, None], across[:-2], jnp.inf), left[1:-1])
    after = jnp.minimum(jnp.where(row_ok[1][:, None], across[2:], jnp.inf), right[1:-1])
    return jnp.isfinite(centre) & (centre < before) & (centre <= after)


def local_minima(
    distance: Float[ArrayLike, "*shape"],
    *,
    rows: Int[ArrayLike, " _n"] | None = None,
    cols: Int[ArrayLike, " _m"] | None = None,
) -> Bool[Array, "*shape"]:
    """The local minima of a distance matrix over the 8-neighbourhood of each entry.

    An entry is a minimum when it is strictly smaller than its neighbours that precede it in row-major order
    and no larger than those that follow it (so of two equal adjacent minima only the first counts). Entries
    on the border of the matrix, or of a block, have fewer neighbours. `+inf` entries are never minima.

    **Arguments:**

    - `distance`: the matrix, shape `(n, m)`.
    - `rows`, `cols`: optional block labels of the rows and columns (the clip of each window, say). Entries
        are only compared with neighbours whose row and column lie in the same blocks as their own, so a
        database of many clips concatenated has the minima of each clip pair's own matrix.

    **Returns:**

    A boolean mask of shape `(n, m)`.
    """
    distance = jnp.asarray(distance)
    if distance.ndim != 2:
        raise ValueError(f"local_minima: `distance` must be a matrix, got shape {distance.shape}")
    n, m = distance.shape
    for name, labels, size in (("rows", rows, n), ("cols", cols, m)):
        if labels is not None and jnp.shape(labels) != (size,):
            raise ValueError(f"local_minima: `{name}` must have shape ({size},), got {jnp.shape(labels)}")
    rows = None if rows is None else jnp.asarray(rows)
    cols = None if cols is None else jnp.asarray(cols)
    row_ok = {d: _same_block(rows, n, d) for d in (-1, 1)}
    col_ok = {d: _same_block(cols, m, d) for d in (-1, 1)}
    # Written out once: the neighbour test reads it at several offsets, and a `distance` computed in the same jit
    # was formed at every one.
    bordered = lax.optimization_barrier(jnp.pad(_without_nan(distance), 1, constant_values=jnp.inf))
    return _minima(bordered, row_ok, col_ok)


def _without_nan(distance: Array) -> Array:
    """NaN as -inf, for `_minima`: an entry next to either is no minimum, and neither is one itself (it is
    not finite), so the rule is unchanged; but no NaN reaches a `minimum`, whose NaN XLA's fast min/max drops."""
    return jnp.where(jnp.isnan(distance), -jnp.inf, distance)


class Thresholds(eqx.Module):
    """Thresholds of the three distances; `inf` switches a distance off. Leaves may be batched (vmap).

    The point-cloud threshold is in metres (the database's root-mean-square distance between aligned windows),
    the linear-momentum threshold in kg m/s, the angular-momentum threshold in kg m^2/s.
    """

    point_cloud: Float[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=math.inf)
    linear: Float[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=math.inf)
    angular: Float[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=math.inf)

    def __check_init__(self):
        shapes = {jnp.shape(self.point_cloud), jnp.shape(self.linear), jnp.shape(self.angular)}
        if len(shapes) != 1:
            raise ValueError(
                f"Thresholds: point_cloud, linear and angular must share one shape, got {shapes}"
            )

    @property
    def metric(self) -> str:
        """`"point_cloud"`, `"momentum"` or `"hybrid"`, from which thresholds are finite (concrete values)."""
        pc = bool(np.all(np.isfinite(np.asarray(self.point_cloud))))
        mom = bool(
            np.all(np.isfinite(np.asarray(self.linear))) | np.all(np.isfinite(np.asarray(self.angular)))
        )
        if pc and mom:
            return "hybrid"
        if mom:
            return "momentum"
        if pc:
            return "point_cloud"
        raise ValueError("Thresholds: no finite threshold, so no metric is selected")


def normalised_distance(
    point_cloud: Float[ArrayLike, "n m"],
    linear: Float[ArrayLike, "n m"],
    angular: Float[ArrayLike, "n m"],
    thresholds: Thresholds,
) -> Float[Array, "n m"]:
    """`max_k d_k / tau_k` over the distances whose threshold is finite: at most 1 exactly where all pass.

    **Arguments:**

    - `point_cloud`, `linear`, `angular`: the three distance matrices, one shape.
    - `thresholds`: scalar `Thresholds`; thresholds must be positive (checked with `eqx.error_if`).

    **Returns:**

    The normalised distance, shape `(n, m)`; `+inf` where a used distance is `+inf` (an excluded pair).
    """
    distances = tuple(jnp.asarray(d) for d in (point_cloud, linear, angular))
    shapes = {d.shape for d in distances}
    if len(shapes) != 1:
        raise ValueError(f"normalised_distance: distance matrices differ in shape: {sorted(shapes)}")
    taus = (thresholds.point_cloud, thresholds.linear, thresholds.angular)
    return normalised(distances, tuple(eqx.error_if(t, t <= 0, "Thresholds must be positive") for t in taus))


def normalised(distances: tuple[Array, ...], taus: tuple[ArrayLike, ...]) -> Array:
    """`normalised_distance` without its checks, for distances of one shape and scalar thresholds: shared by
    the dense and sparse paths, so that both give the same numbers bit for bit."""
    out = jnp.zeros(distances[0].shape, jnp.result_type(*distances))
    unknown = jnp.zeros(distances[0].shape, bool)
    for d, tau in zip(distances, taus, strict=True):
        # Thresholds are applied in the distances' own precision, so that every path gives the same candidates.
        tau = jnp.asarray(tau).astype(d.dtype)
        # An unused distance (infinite threshold) contributes 0 even where it is +inf: inf / inf would be NaN.
        ratio = jnp.where(jnp.isinf(tau), 0.0, d / jnp.where(jnp.isinf(tau), 1.0, tau))
        out = jnp.maximum(out, ratio)
        unknown = unknown | jnp.isnan(ratio)
    # NaN said explicitly, not left to `maximum`: compiled with fast min/max (`transition_mask`), it drops NaN.
    return jnp.where(unknown, jnp.nan, out)


class TransitionDatabase(eqx.Module):
    """All-pairs window distances of a set of clips, and where each window lies.

    Built by `transition_database` from motions, or directly from matrices (tests, other kernels).

    **Fields:**

    - `point_cloud`: root-mean-square distance in metres between the joint positions of window `i` and window
        `j` after the best rotation about the vertical and translation on the floor.
    - `linear`, `angular`: distances between the whole-body linear (kg m/s) and angular (kg m^2/s) momenta at
        the middle frames of the two windows.
    - `alignment`: the `(w, w)` `Alignment` that carries window `j` onto window `i`, as returned by the
        point-cloud kernel.
    - `clip`: the clip of each window; `start`: its first frame in the concatenated frames.
    - `clip_frames`: frames per clip (static); `window`: frames per window (static).
    """

    point_cloud: Float[ArrayLike, "w w"]
    linear: Float[ArrayLike, "w w"]
    angular: Float[ArrayLike, "w w"]
    alignment: Alignment
    clip: Int[ArrayLike, " w"]
    start: Int[ArrayLike, " w"]
    clip_frames: tuple[int, ...] = eqx.field(static=True)
    window: int = eqx.field(static=True)

    def __check_init__(self):
        w = self.clip.shape[0]
        for name in ("point_cloud", "linear", "angular", "alignment"):
            if getattr(self, name).shape != (w, w):
                raise ValueError(
                    f"TransitionDatabase: `{name}` must have shape ({w}, {w}), got {getattr(self, name).shape}"
                )
        if self.start.shape != (w,):
            raise ValueError(f"TransitionDatabase: `start` must have shape ({w},), got {self.start.shape}")
        if self.window < 1:
            raise ValueError(f"TransitionDatabase: `window` must be >= 1, got {self.window}")
        if w != sum(max(n - self.window + 1, 0) for n in self.clip_frames):
            raise ValueError(
                f"TransitionDatabase: {w} windows do not match clip_frames {self.clip_frames} with window {self.window}"
            )

    @property
    def clip_offsets(self) -> np.ndarray:
        """First frame of each clip in the concatenated frames, and the total, shape `(clips + 1,)`."""
        return np.concatenate([[0], np.cumsum(self.clip_frames)])

    def pair_alignments(self) -> Alignment:
        """The alignments on the host, indexed by window pair (`[i, j]`), as `TransitionSet.pair_alignments()`
        looks its transitions up: what synthesis and path search read."""
        return jax.tree.map(np.asarray, self.alignment)

    def allowed(self) -> Bool[Array, "w w"]:
        """Pairs that make a usable transition.

        Excluded: a transition that leaves at the first frame of a clip or arrives after its last (an empty
        node), and one within the same clip that moves by at most one window (it would replay or skip a
        fraction of a step: Kovar's trivial transitions along the diagonal).
        """
        leaves, arrives = self._ends()
        return _allowed(self.window, (leaves, self.clip, self.start), (arrives, self.clip, self.start))

    def _ends(self) -> tuple[Bool[Array, " w"], Bool[Array, " w"]]:
        """Per window, whether a transition may leave at it (it is not at its clip's first frame) and arrive
        on it (the clip goes on after it)."""
        offsets = jnp.asarray(self.clip_offsets)
        local = self.start - offsets[self.clip]
        frames = jnp.asarray(self.clip_frames)[self.clip]
        return local >= 1, local + self.window <= frames - 1


def _allowed(
    window: int,
    rows: tuple[Bool[Array, " n"], Int[ArrayLike, " n"], Int[ArrayLike, " n"]],
    cols: tuple[Bool[Array, " m"], Int[ArrayLike, " m"], Int[ArrayLike, " m"]],
) -> Bool[Array, "n m"]:
    """`TransitionDatabase.allowed` between some windows: `rows` are `(leaves, clip, start)` of the windows
    left, `cols` `(arrives, clip, start)` of those arrived on (see `TransitionDatabase._ends`)."""
    (leaves, clip_r, start_r), (arrives, clip_c, start_c) = rows, cols
    # In int32, which holds any concatenation's frame numbers: with x64 on, int64 comparisons took the
    # blocks of `transition_mask` twice as long, their vectors half as wide as float32's.
    clip_r, start_r, clip_c, start_c = (
        jnp.asarray(x).astype(jnp.int32) for x in (clip_r, start_r, clip_c, start_c)
    )
    same = clip_r[:, None] == clip_c[None, :]
    near = jnp.abs(start_r[:, None] - start_c[None, :]) <= window
    return leaves[:, None] & arrives[None, :] & ~(same & near)


def window_layout(clip_frames: tuple[int, ...], window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the windows of concatenated clips lie.

    **Arguments:**

    - `clip_frames`: frames per clip.
    - `window`: frames per window.

    **Returns:**

    `(clip, start, keep)`: the clip and first frame (in the concatenated frames) of every window that fits in
    its clip, and for each window start of the concatenation (`total - window + 1` of them) whether it is kept
    (a window that straddles two clips is not).
    """
    offsets = np.concatenate([[0], np.cumsum(clip_frames)])
    total = int(offsets[-1])
    starts = np.arange(max(total - window + 1, 0))
    clip_of = np.searchsorted(offsets, starts, side="right") - 1
    keep = starts + window <= offsets[clip_of + 1]
    return clip_of[keep], starts[keep], keep


# Bytes of one block of rows of the normalised distance in `transition_mask`: about a core's L2 cache, written
# once and read back from it, and far below glibc's 32 MB mmap threshold, past which every call faulted its
# buffers in afresh (a W × W float32 intermediate at 3856 windows cost 30-45 ms that way). Blocks of 0.5 to
# 4 MB measured alike on the shared 2-core machine, of 0.25 MB slower.
_BLOCK_BYTES = 2**20


def transition_mask(
    database: TransitionDatabase, thresholds: Thresholds, *, block_rows: int | None = None
) -> Bool[Array, "w w"]:
    """Transition candidates: local minima of the normalised distance, within all thresholds, allowed.

    Minima are taken within each clip pair's block of the matrix; compiled (one compilation per database
    shape: run eagerly, its dozen W × W operations cost 3.4-4.4 s at 3856 windows), and vmap-able over batched
    `thresholds`. The matrix is formed a block of rows at a time, each block with the rows above and below it,
    so that nothing but the three distances and the mask is W × W.

    **Arguments:**

    - `database`: the window distances.
    - `thresholds`: scalar `Thresholds` (vmap for a sweep).
    - `block_rows`: rows of the normalised distance formed at a time (static); the default takes about 1 MB of
        them. The mask does not depend on it.

    **Returns:**

    Boolean mask of shape `(w, w)`: `[i, j]` is a transition from window `i` to window `j`.
    """
    w = database.clip.shape[0]
    if block_rows is not None and block_rows < 1:
        raise ValueError(f"transition_mask: `block_rows` must be >= 1, got {block_rows}")
    default = max(1, _BLOCK_BYTES // (4 * max(w, 1)))
    return _transition_mask(
        database, thresholds, count=max(1, min(w, default if block_rows is None else block_rows))
    )


# Compiled with XLA's fast min/max, whose `minimum` and `maximum` drop NaN: `normalised` and `_without_nan` say
# NaN explicitly, so the mask is the one of the default lowering, 20-25 % sooner at 3856 windows (the
# neighbour minima are most of its work). Compiler options hold for an outermost jit: inside another one, or
# vmapped, the same mask comes from the default lowering.
@functools.partial(jax.jit, static_argnames="count", compiler_options={"xla_cpu_enable_fast_min_max": True})
def _transition_mask(
    database: TransitionDatabase, thresholds: Thresholds, *, count: int
) -> Bool[Array, "w w"]:
    """`transition_mask` in blocks of `count` rows."""
    w = database.clip.shape[0]
    row_ok = {d: _same_block(database.clip, w, d) for d in (-1, 1)}
    leaves, arrives = database._ends()
    arrive_on = (arrives, database.clip, database.start)
    distances = (database.point_cloud, database.linear, database.angular)

    def block(k, mask):
        first = jnp.minimum(k * count, w - count)  # the last block overlaps the one before it: one shape
        # The block's rows and the rows above and below it, an edge row repeated (it is never compared).
        halo = jnp.clip(first - 1 + jnp.arange(count + 2), 0, w - 1)
        rows = halo[1:-1]
        s = normalised_distance(*(jnp.take(d, halo, axis=0) for d in distances), thresholds)
        # Edge columns repeated too (`mode="edge"`, which JAX builds by concatenation): fused after the
        # divisions, the constant pad of `local_minima` (`lax.pad`) ran 5x slower on XLA's CPU backend than they
        # did. Written out once, as in `local_minima`.
        bordered = lax.optimization_barrier(jnp.pad(_without_nan(s), ((0, 0), (1, 1)), mode="edge"))
        # Minima are found on the full matrix and excluded pairs dropped afterwards, so the slope down into
        # the diagonal valley of a clip against itself yields no spurious candidates at the exclusion's edge.
        minima = _minima(bordered, {d: ok[rows] for d, ok in row_ok.items()}, row_ok)
        allowed = _allowed(
            database.window, (leaves[rows], database.clip[rows], database.start[rows]), arrive_on
        )
        candidates = minima & (bordered[1:-1, 1:-1] <= 1.0) & allowed
        return lax.dynamic_update_slice_in_dim(mask, candidates, first, axis=0)

    return lax.fori_loop(0, -(-w // count), block, jnp.zeros((w, w), bool))


# Clips differ in length: the frame axis is not bound across the sequences (`_frames`).
def transition_database(
    positions: Sequence[Float[ArrayLike, "_frames joints 3"]],
    linear_momentum: Sequence[Float[ArrayLike, "_frames 3"]],
    angular_momentum: Sequence[Float[ArrayLike, "_frames 3"]],
    *,
    window: int,
    heading_invariant: bool = True,
    joint_weights: Float[ArrayLike, " joints"] | None = None,
    dtype=jnp.float32,
) -> TransitionDatabase:
    """All-pairs window distances of a set of clips, with the kernels of `point_cloud_distance` and
    `momentum_distance`.

    The clips are concatenated and compared in one call; windows that straddle two clips are dropped.

    **Arguments:**

    - `positions`: per clip, joint positions `(frames, joints, 3)` from `forward_kinematics`, metres, Y up.
    - `linear_momentum`, `angular_momentum`: per clip, whole-body momenta per frame (kg m/s, kg m^2/s about
        the centre of mass), e.g. from `momentum`.
    - `window`: frames per window (Kovar's `k`).
    - `heading_invariant`: compare B's momenta rotated by the pair's floor alignment, as a transition sees them
        (default); `False` compares them as recorded, as the report's framework did.
    - `joint_weights`: weights of the point cloud's joints (default uniform).
    - `dtype`: working precision of the kernels.

    **Returns:**

    A `TransitionDatabase`. Momenta are compared at the middle frame of each window (`window // 2`).
    A pair whose windows hold a non-finite position, or whose momenta are not finite, is `+inf` in all three
    distances (never a transition; its alignment is NaN when the positions are at fault); the other pairs
    are unaffected.
    """
    if not (len(positions) == len(linear_momentum) == len(angular_momentum)) or not positions:
        raise ValueError("transition_database: give positions and both momenta for the same, nonempty, clips")
    check_weights("joint_weights", joint_weights)  # here: inside `_database_matrices` they are traced
    frames = tuple(int(jnp.shape(x)[0]) for x in positions)
    for c, (p, ell) in enumerate(zip(linear_momentum, angular_momentum, strict=True)):
        if jnp.shape(p) != (frames[c], 3) or jnp.shape(ell) != (frames[c], 3):
            raise ValueError(f"transition_database: clip {c}'s momenta must have shape ({frames[c]}, 3)")
        if frames[c] < window + 2:
            raise ValueError(f"transition_database: clip {c} has {frames[c]} frames, fewer than window + 2")
    clip, start, keep = window_layout(frames, window)
    matrices = _database_matrices(
        jnp.concatenate([jnp.asarray(x) for x in positions]),
        jnp.concatenate([jnp.asarray(x) for x in linear_momentum]),
        jnp.concatenate([jnp.asarray(x) for x in angular_momentum]),
        jnp.asarray(np.flatnonzero(keep)),
        jnp.asarray(start + window // 2),
        window=window,
        heading_invariant=heading_invariant,
        joint_weights=joint_weights,
        dtype=dtype,
    )
    return TransitionDatabase(
        **matrices,
        clip=jnp.asarray(clip),
        start=jnp.asarray(start),
        clip_frames=frames,
        window=window,
    )


@eqx.filter_jit
def _database_matrices(positions, p, ell, kept, middles, *, window, heading_invariant, joint_weights, dtype):
    """The kept windows' distance and alignment matrices. One compiled function: eager fancy indexing of
    the N x N matrices costs 7x the same gathers compiled (0.15 s against 0.02 s each at 4207² on a CPU)."""
    grid = (kept[:, None], kept[None, :])
    d, alignment = point_cloud_distance(
        positions, window=window, joint_weights=joint_weights, return_alignment=True, dtype=dtype
    )
    clips = Momentum(linear=p, angular=ell)
    # Momenta are compared at the middle frame of each window: aligned, their matrices are indexed by window
    # start (like `d`), raw by frame.
    if heading_invariant:
        lin, ang = momentum_distance(clips, clips, alignment=alignment.theta, offset=window // 2, dtype=dtype)
        rows = kept
    else:
        lin, ang = momentum_distance(clips, clips, dtype=dtype)
        rows = middles
    lin, ang = lin[rows[:, None], rows[None, :]], ang[rows[:, None], rows[None, :]]
    alignment = alignment[grid]
    # A pair without a motion (a window holding a non-finite frame) or with an unknown (NaN) distance is
    # never a transition: +inf in all three matrices, whichever metric the thresholds select.
    unknown = ~jnp.isfinite(alignment.theta)
    never = lambda x: jnp.where(unknown | jnp.isnan(x), jnp.inf, x)
    return dict(
        # `point_cloud_distance` with unit total weight is a mean squared distance: its root is in metres.
        point_cloud=never(jnp.sqrt(jnp.maximum(d[grid], 0.0))),
        linear=never(lin),
        angular=never(ang),
        alignment=alignment,
    )


# Centre first, then the neighbours before and after it in row-major order (the tie rule of `local_minima`).
_OFFSETS = ((0, 0), *_BEFORE, *_AFTER)


def neighbourhoods(database: TransitionDatabase, rows, cols) -> Float[np.ndarray, "m 9 3"]:
    """The three distances at some entries and their 8 neighbours, for `sparse_transition_masks`.

    **Arguments:**

    - `database`: the window distances.
    - `rows`, `cols`: the entries, shape `(m,)` each.

    **Returns:**

    `(m, 9, 3)`: the point-cloud, linear and angular distances of each entry (slot 0) and of its neighbours in
    the order of `_OFFSETS`; `+inf` for a neighbour outside the matrix or the entry's clip-pair block.
    """
    rows, cols = np.asarray(rows), np.asarray(cols)
    clip = np.asarray(database.clip)
    w = clip.shape[0]
    matrices = [np.asarray(getattr(database, name)) for name in ("point_cloud", "linear", "angular")]
    out = np.empty((rows.shape[0], len(_OFFSETS), 3), dtype=matrices[0].dtype)
    for slot, (di, dj) in enumerate(_OFFSETS):
        i, j = rows + di, cols + dj
        valid = (i >= 0) & (i < w) & (j >= 0) & (j < w)
        i, j = np.clip(i, 0, w - 1), np.clip(j, 0, w - 1)
        valid &= (clip[i] == clip[rows]) & (clip[j] == clip[cols])
        for k, d in enumerate(matrices):
            out[:, slot, k] = np.where(valid, d[i, j], np.inf)
    return out


@jax.jit
def sparse_transition_masks(
    values: Float[ArrayLike, "m 9 3"], thresholds: Float[ArrayLike, "c 3"]
) -> Bool[Array, "c m"]:
    """`transition_mask` restricted to some entries, for many threshold configurations at once.

    **Arguments:**

    - `values`: `neighbourhoods(database, rows, cols)` of entries that are allowed.
    - `thresholds`: `(c, 3)` point-cloud, linear and angular thresholds per configuration (`inf`: unused).

    **Returns:**

    `(c, m)`: whether each entry is a transition under each configuration; equal to `transition_mask` at those
    entries.
    """
    values = jnp.asarray(values)
    tau = jnp.asarray(thresholds).astype(values.dtype)  # the precision of the distances, as `transition_mask`
    unused = jnp.isinf(tau)[:, None, None, :]
    ratio = jnp.where(unused, 0.0, values[None] / jnp.where(unused, 1.0, tau[:, None, None, :]))
    s = jnp.max(ratio, axis=-1)  # (c, m, 9)
    centre = s[..., 0]
    before = jnp.all(centre[..., None] < s[..., 1 : 1 + len(_BEFORE)], axis=-1)
    after = jnp.all(centre[..., None] <= s[..., 1 + len(_BEFORE) :], axis=-1)
    return before & after & (centre <= 1.0)


def undominated(values: np.ndarray, pattern: np.ndarray) -> np.ndarray:
    """Entries of `neighbourhoods` that can be a local minimum of `max_k d_k / tau_k` for some thresholds.

    `pattern` marks the distances used (finite thresholds).

    A neighbour no larger than the entry in every used distance is no larger in the normalised distance,
    whatever the thresholds: if it comes before the entry (a tie loses) or is strictly smaller in every used
    distance, the entry is never a candidate.
    """
    centre, around = values[:, :1, pattern], values[:, 1:, pattern]
    before = len(_BEFORE)
    beaten = np.all(around[:, :before] <= centre, axis=-1).any(axis=1)
    beaten |= np.all(around[:, before:] < centre, axis=-1).any(axis=1)
    return ~beaten & np.all(np.isfinite(centre[:, 0]), axis=-1)
