"""Transitions of a whole library without its W × W matrices: computed tile by tile, kept as a list.

`transition_mask(transition_database(...), thresholds)` holds six dense W × W matrices; at 10⁵ windows they
would need about 240 GB. `sparse_transitions` computes the same transitions tile by tile: in each tile (with a
one-window halo) the point-cloud distance, the floor alignment, both momentum distances (B's momenta rotated by
the pair's θ, heading-invariant as the dense path), the normalised score `max_k d_k / τ_k` of the metric asked
for, its local minima within each clip pair (the tie rule of `local_minima`), the thresholds and the allowed
pairs (`TransitionDatabase.allowed`). The tile's transitions are appended to one buffer that the tile loop
carries, so memory is O(tile² + transitions), and everything runs in one compiled call.

The clips are concatenated and their windows laid out as in the dense database: windows that straddle two clips
are compared too (the kernels run over the concatenation) but belong to no clip, so they are never a
transition and never a neighbour in the local-minimum test, exactly as a block boundary of `local_minima`. A
library against itself computes only the tiles on and above the diagonal: each also gives the transposed view,
the pair `(j, i)` with the same point-cloud distance, the inverse floor motion (`−θ`) and its own momentum
distances, as the dense path mirrors its matrices.
"""

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh
from jaxtyping import ArrayLike, Bool, Float, Int

from ._alignment import Alignment, safe_atan2
from ._distances import (
    _Clip,
    _combine,
    _cross_terms,
    _momentum_rows,
    _rotation,
    _setup,
    _shift,
    _slice_clip,
    _tile_sizes,
    _Weights,
)
from ._sharding import device_count, map_row_blocks, row_blocks
from ._transitions import _AFTER, _BEFORE, Thresholds, window_layout

# Per transition: rows (window i) and columns (window j) as concatenated-window indices, then the values.
_INT_FIELDS = ("i", "j")
_FLOAT_FIELDS = ("point_cloud", "linear", "angular", "score", "theta", "x0", "z0")


class TransitionSet(eqx.Module):
    """The transitions of a library, as a list: what `transition_mask` marks, with its distances and motions.

    Windows are numbered as in `TransitionDatabase` (the windows of every clip in order, those straddling two
    clips left out): window `w` covers frames `start[w] .. start[w] + window - 1` of clip `clip[w]`. Transition
    `t` leaves at window `pairs[t, 0]` and arrives on window `pairs[t, 1]`; transitions are sorted by that pair.

    **Fields:**

    - `pairs`: `(t, 2)` windows `(i, j)` of each transition.
    - `point_cloud`: root-mean-square distance in metres between the aligned windows.
    - `linear`, `angular`: momentum distances (kg m/s, kg m²/s) at the windows' middle frames.
    - `score`: the normalised distance `max_k d_k / τ_k` (at most 1).
    - `alignment`: the floor motion carrying window `j` onto window `i`, shape `(t,)`.
    - `clip`, `start`: per window, its clip and first frame in the concatenated frames.
    - `clip_frames`, `window`: the layout (static).
    """

    pairs: Int[np.ndarray, "t 2"]
    point_cloud: Float[np.ndarray, " t"]
    linear: Float[np.ndarray, " t"]
    angular: Float[np.ndarray, " t"]
    score: Float[np.ndarray, " t"]
    alignment: Alignment
    clip: Int[np.ndarray, " w"]
    start: Int[np.ndarray, " w"]
    clip_frames: tuple[int, ...] = eqx.field(static=True)
    window: int = eqx.field(static=True)

    def __check_init__(self):
        t = self.pairs.shape[0]
        if self.pairs.shape != (t, 2):
            raise ValueError(f"TransitionSet: `pairs` must have shape (t, 2), got {self.pairs.shape}")
        for name in ("point_cloud", "linear", "angular", "score"):
            if np.shape(getattr(self, name)) != (t,):
                raise ValueError(
                    f"TransitionSet: `{name}` must have shape ({t},), got {np.shape(getattr(self, name))}"
                )
        if np.shape(self.alignment.theta) != (t,):
            raise ValueError(
                f"TransitionSet: `alignment` must have shape ({t},), got {np.shape(self.alignment.theta)}"
            )
        w = sum(max(n - self.window + 1, 0) for n in self.clip_frames)
        if np.shape(self.clip) != (w,) or np.shape(self.start) != (w,):
            raise ValueError(
                f"TransitionSet: `clip` and `start` must have shape ({w},) for clip_frames and window"
            )

    @property
    def num_transitions(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def num_windows(self) -> int:
        return int(self.clip.shape[0])

    @property
    def clip_offsets(self) -> np.ndarray:
        """First frame of each clip in the concatenated frames, and the total, shape `(clips + 1,)`."""
        return np.concatenate([[0], np.cumsum(self.clip_frames)])

    def pair_alignments(self) -> "PairAlignments":
        """The transitions' alignments on the host, indexed by window pair (`[i, j]`) as
        `TransitionDatabase.pair_alignments()` indexes its matrices: what synthesis and path search read."""
        return PairAlignments(self.pairs, self.num_windows, jax.tree.map(np.asarray, self.alignment))


class PairAlignments:
    """Per-transition alignments looked up by window pair: `table[i, j]` is the `Alignment` of the transition
    `(i, j)` (a binary search over the sorted pairs, O(log t)); a pair that is no transition raises
    `KeyError`."""

    def __init__(self, pairs: np.ndarray, windows: int, alignment: Alignment):
        self._keys = pairs[:, 0].astype(np.int64) * windows + pairs[:, 1]
        self._windows = windows
        self._alignment = alignment

    def __getitem__(self, index) -> Alignment:
        i, j = (np.asarray(x, dtype=np.int64) for x in index)  # scalars or arrays of pairs
        key = i * self._windows + j
        n = np.minimum(np.searchsorted(self._keys, key), max(self._keys.shape[0] - 1, 0))
        missing = (self._keys[n] != key) if self._keys.shape[0] else np.ones(key.shape, dtype=bool)
        if np.any(missing):
            bad = np.flatnonzero(np.ravel(missing))[0]
            raise KeyError(
                f"windows ({int(np.ravel(i)[bad])}, {int(np.ravel(j)[bad])}) are not a transition of this set"
            )
        return self._alignment[n]


def _window_fields(
    frames: tuple[int, ...], window: int, count: int, halo: int, p, ell
) -> dict[str, np.ndarray]:
    """Per concatenated window `-halo .. count + halo - 1`: its clip (−1 if it straddles two clips or is
    padding), whether a transition may leave at it and arrive on it, and its middle frame's momenta."""
    total = sum(frames)
    n = total - window + 1
    offsets = np.concatenate([[0], np.cumsum(frames)])
    starts = np.arange(count + 2 * halo) - halo
    real = (starts >= 0) & (starts < n)
    clip_of = np.clip(np.searchsorted(offsets, starts, side="right") - 1, 0, len(frames) - 1)
    inside = real & (starts + window <= offsets[clip_of + 1])
    local = starts - offsets[clip_of]
    middle = np.clip(starts + window // 2, 0, total - 1)
    return dict(
        clip=np.where(inside, clip_of, -1).astype(np.int32),
        leaves=inside & (local >= 1),
        arrives=inside & (local + window <= np.asarray(frames)[clip_of] - 1),
        linear=np.asarray(p)[middle],
        angular=np.asarray(ell)[middle],
    )


class _Extra(eqx.Module):
    """Per-window fields beside the point-cloud operands (the same padded layout, halo included)."""

    clip: Int[ArrayLike, " n"]
    leaves: Bool[ArrayLike, " n"]
    arrives: Bool[ArrayLike, " n"]
    linear: Float[ArrayLike, "n 3"]
    angular: Float[ArrayLike, "n 3"]


def _halo_tile(
    ta: _Clip, tb: _Clip, ea: _Extra, eb: _Extra, w: _Weights, *, k, dt, heading_invariant, symmetric
):
    """One tile with its halo: everything the minima and the picks need, computed once."""
    cos_term, sin_term, height, frame_a, frame_b = _cross_terms(ta, tb, w, k, dt)
    d = jnp.sqrt(_combine(ta.spread, tb.spread, cos_term, sin_term, height))
    theta = safe_atan2(sin_term, cos_term)
    out = dict(
        point_cloud=d, cos_term=cos_term, sin_term=sin_term, theta=theta, frame_a=frame_a, frame_b=frame_b
    )
    # Momenta are computed whatever the metric: the thresholds stay run-time values, so that one compilation
    # serves every metric and configuration.
    rotation = theta if heading_invariant else None
    out["linear"], out["angular"] = _momentum_rows(
        ea.linear, ea.angular, rotation, eb.linear, eb.angular, dt=dt
    )
    if symmetric and heading_invariant:
        # The transposed view (B's windows leaving, A's arriving, the inverse motion −θ), computed directly as
        # the dense path's mirrored matrices are.
        out["linear_t"], out["angular_t"] = _momentum_rows(
            eb.linear, eb.angular, -theta.T, ea.linear, ea.angular, dt=dt
        )
    elif symmetric:
        # Raw distances are symmetric, bit for bit.
        out["linear_t"], out["angular_t"] = out["linear"].T, out["angular"].T
    return out


def _score(d, lin, ang, tau, dt):
    """`normalised_distance` of one tile: `max_k d_k / τ_k`, an infinite `τ_k` contributing 0, in the
    distances' precision."""
    s = jnp.zeros(d.shape, dt)
    for x, t in zip((d, lin, ang), tau, strict=True):
        t = t.astype(dt)
        s = jnp.maximum(s, jnp.where(jnp.isinf(t), 0.0, x / jnp.where(jnp.isinf(t), 1.0, t)))
    return s


def _minima(s, clip_r, clip_c, rows, cols):
    """The tile centre's local minima of `s` (halo tile `(rows + 2, cols + 2)`), `local_minima`'s rule:
    strictly below the neighbours before it in row-major order, no larger than those after it; neighbours in
    another clip pair (or straddling windows, clip −1) are not compared."""
    centre = s[1:-1, 1:-1]
    same_r, same_c = clip_r[1:-1], clip_c[1:-1]
    keep = (same_r >= 0)[:, None] & (same_c >= 0)[None, :]
    for offsets, compare in ((_BEFORE, jnp.less), (_AFTER, jnp.less_equal)):
        for di, dj in offsets:
            neighbour = s[1 + di : 1 + di + rows, 1 + dj : 1 + dj + cols]
            valid = (clip_r[1 + di : 1 + di + rows] == same_r)[:, None] & (
                clip_c[1 + dj : 1 + dj + cols] == same_c
            )[None, :]
            keep &= ~valid | compare(centre, neighbour)
    return keep


def _allowed(ea: _Extra, eb: _Extra, first_r, first_c, rows, cols, k):
    """`TransitionDatabase.allowed` on the tile centre (concatenated-window indices from `first_r`, `first_c`)."""
    i = first_r + jnp.arange(rows)
    j = first_c + jnp.arange(cols)
    cr, cc = ea.clip[1:-1], eb.clip[1:-1]
    near = (cr[:, None] == cc[None, :]) & (jnp.abs(i[:, None] - j[None, :]) <= k)
    return ea.leaves[1:-1, None] & eb.arrives[None, 1:-1] & ~near, i, j


def _pick(keep, fields, i, j, cos_term, sin_term, at_p, at_q, per_row, per_tile):
    """The kept entries of a tile centre, padded to `per_tile`; their count, and the most in one row.

    Two stages of `top_k` on the entries' indices as float32 keys (exact below 2^24): each row's first
    `per_row` kept columns, then the first `per_tile` of those. A flat `top_k` over the tile costs several
    times more; `jnp.nonzero`'s cumsum 20 times more on a CPU, and XLA's CPU `top_k` of integer keys sorts.
    """
    n, m = keep.shape
    row_counts = jnp.sum(keep, axis=1, dtype=jnp.int32)
    column = jnp.broadcast_to(jnp.arange(m, dtype=jnp.float32), (n, m))
    key, c = lax.top_k(jnp.where(keep, -column, -jnp.inf), per_row)
    slot = jnp.arange(n * per_row, dtype=jnp.float32).reshape(n, per_row)
    _, flat = lax.top_k(jnp.where(jnp.isfinite(key), -slot, -jnp.inf).ravel(), per_tile)
    r, c = flat // per_row, c.ravel()[flat]
    picked = {name: x[1:-1, 1:-1][r, c] for name, x in fields.items()}
    ct, st = cos_term[1:-1, 1:-1][r, c], sin_term[1:-1, 1:-1][r, c]
    _, cos, sin = _rotation(ct, st)
    (local_p, origin_p), (local_q, origin_q) = at_p, at_q
    lp, lq = local_p[1:-1][r], local_q[1:-1][c]
    x0, z0 = _shift(
        cos,
        sin,
        ((lp[:, 0], lp[:, 1]), origin_p.astype(cos.dtype)),
        ((lq[:, 0], lq[:, 1]), origin_q.astype(cos.dtype)),
    )
    picked.update(x0=x0, z0=z0)
    return (jnp.sum(row_counts, dtype=jnp.int32), jnp.max(row_counts)), i[r], j[c], picked


def _sparse_rows(
    a: _Clip,
    ea: _Extra,
    first_row,
    b: _Clip,
    eb: _Extra,
    w: _Weights,
    tau,
    *,
    k,
    rows,
    cols,
    dt,
    heading_invariant,
    symmetric,
    capacity,
    per_tile,
    per_row,
):
    """A device's row block against all of B, tile by tile, appending each tile's transitions to a buffer.

    Returns the buffer (`capacity + per_tile` slots, the first `count` filled when `count <= capacity`), the
    total `count` and the most transitions of one tile and of one tile row, all exact even when some did not
    fit, so that a rerun can size the buffers."""
    row_tiles = (a.spread.shape[0] - 2) // rows
    col_tiles = (b.spread.shape[0] - 2) // cols
    halo = functools.partial(
        _halo_tile, w=w, k=k, dt=dt, heading_invariant=heading_invariant, symmetric=symmetric
    )

    def slice_extra(e, start, n):
        return jax.tree.map(lambda x: lax.dynamic_slice_in_dim(x, start, n), e)

    def tile(pair):
        r, c = pair[0] * rows, pair[1] * cols
        ta, tb = _slice_clip(a, r, rows + 2, k), _slice_clip(b, c, cols + 2, k)
        xa, xb = slice_extra(ea, r, rows + 2), slice_extra(eb, c, cols + 2)
        return halo(ta, tb, xa, xb), xa, xb

    def view(t, xa, xb, r0, c0, transposed):
        """The kept entries of the tile (or of its transpose: rows from B, columns from A)."""
        if transposed:
            xa, xb = xb, xa
            r0, c0 = c0, r0
            d = t["point_cloud"].T
            lin, ang = t["linear_t"], t["angular_t"]
            theta, cos_term, sin_term = -t["theta"].T, t["cos_term"].T, -t["sin_term"].T
            at_p, at_q = t["frame_b"], t["frame_a"]
        else:
            d, lin, ang = t["point_cloud"], t["linear"], t["angular"]
            theta, cos_term, sin_term = t["theta"], t["cos_term"], t["sin_term"]
            at_p, at_q = t["frame_a"], t["frame_b"]
        n, m = d.shape[0] - 2, d.shape[1] - 2
        s = _score(d, lin, ang, tau, dt)
        allowed, i, j = _allowed(xa, xb, r0, c0, n, m, k)
        keep = _minima(s, xa.clip, xb.clip, n, m) & (s[1:-1, 1:-1] <= 1) & allowed
        fields = dict(point_cloud=d, linear=lin, angular=ang, score=s, theta=theta)
        return _pick(keep, fields, i, j, cos_term, sin_term, at_p, at_q, per_row, per_tile)

    def append(carry, found, keep=True):
        buffer, count, most = carry
        (n, row_most), i, j, picked = found
        n = jnp.where(keep, n, 0)
        new = dict(
            i=i.astype(jnp.int32), j=j.astype(jnp.int32), **{f: picked[f].astype(dt) for f in _FLOAT_FIELDS}
        )
        at = jnp.minimum(count, capacity)
        buffer = {f: lax.dynamic_update_slice_in_dim(buffer[f], new[f], at, 0) for f in buffer}
        return buffer, count + n, jnp.maximum(most, jnp.stack([n, jnp.where(keep, row_most, 0)]))

    def step(carry, pair):
        # Materialised in a conditional's branch: the halo tile feeds eight neighbour comparisons and the picks,
        # and fused into each XLA would recompute it.
        t, xa, xb = lax.cond(
            pair[0] >= 0, tile, lambda p: jax.tree.map(jnp.zeros_like, jax.eval_shape(tile, p)), pair
        )
        r0, c0 = first_row + pair[0] * rows, pair[1] * cols
        if not symmetric:
            return append(carry, view(t, xa, xb, r0, c0, False)), None
        # A diagonal tile gives its entries once, from the transposed view: the dense kernel writes a diagonal
        # tile's transpose over it, so its values (to the last bit) are those of the transposed tile.
        carry = append(carry, view(t, xa, xb, r0, c0, False), pair[0] != pair[1])
        return append(carry, view(t, xa, xb, r0, c0, True)), None

    if symmetric:
        pairs = [(r, c) for r in range(row_tiles) for c in range(r, col_tiles)]
    else:
        pairs = [(r, c) for r in range(row_tiles) for c in range(col_tiles)]
    size = capacity + per_tile
    buffer = {f: jnp.zeros((size,), jnp.int32) for f in _INT_FIELDS} | {
        f: jnp.zeros((size,), dt) for f in _FLOAT_FIELDS
    }
    carry = (buffer, jnp.zeros((), jnp.int32), jnp.zeros((2,), jnp.int32))
    buffer, count, most = lax.scan(step, carry, jnp.asarray(pairs, dtype=jnp.int32))[0]
    return buffer, count, most


@eqx.filter_jit
def _buffers(
    positions,
    extra_a,
    extra_b,
    tau,
    *,
    window,
    joint_weights,
    dtype,
    tile,
    mesh,
    heading_invariant,
    capacity,
    per_tile,
    per_row,
):
    s = _setup(positions, None, window, joint_weights, None, dtype, tile, mesh, dense=False)
    devices = device_count(mesh)
    per_device = s["a"].spread.shape[1] - 2
    extra_a = jax.tree.map(lambda x: row_blocks(x, devices, per_device, per_device + 2), extra_a)
    kernel = functools.partial(
        _sparse_rows,
        k=s["k"],
        rows=s["rows"],
        cols=s["cols"],
        dt=s["dt"],
        heading_invariant=heading_invariant,
        symmetric=s["symmetric"],
        capacity=capacity,
        per_tile=per_tile,
        per_row=per_row,
    )
    return map_row_blocks(kernel, mesh, (s["a"], extra_a, s["firsts"]), (s["b"], extra_b, s["w"], tau))


def _host(x) -> np.ndarray:
    """A (possibly multi-host, sharded) array on this host, whole."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _check_clips(positions, linear_momentum, angular_momentum, window, caller) -> tuple[int, ...]:
    if not (len(positions) == len(linear_momentum) == len(angular_momentum)) or not positions:
        raise ValueError(f"{caller}: give positions and both momenta for the same, nonempty, clips")
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"{caller}: `window` must be a positive int, got {window!r}")
    frames = tuple(int(np.shape(x)[0]) for x in positions)
    for c, (x, p, ell) in enumerate(zip(positions, linear_momentum, angular_momentum, strict=True)):
        if np.ndim(x) != 3 or np.shape(x)[-1] != 3 or np.shape(x)[1] != np.shape(positions[0])[1]:
            raise ValueError(
                f"{caller}: clip {c}'s positions must have shape (frames, joints, 3), got {np.shape(x)}"
            )
        if np.shape(p) != (frames[c], 3) or np.shape(ell) != (frames[c], 3):
            raise ValueError(f"{caller}: clip {c}'s momenta must have shape ({frames[c]}, 3)")
        if frames[c] < window + 2:
            raise ValueError(f"{caller}: clip {c} has {frames[c]} frames, fewer than window + 2")
    return frames


def sparse_transitions(
    positions: Sequence[Float[ArrayLike, "_frames joints 3"]],
    linear_momentum: Sequence[Float[ArrayLike, "_frames 3"]],
    angular_momentum: Sequence[Float[ArrayLike, "_frames 3"]],
    thresholds: Thresholds,
    *,
    window: int,
    heading_invariant: bool = True,
    joint_weights: Float[ArrayLike, " joints"] | None = None,
    dtype=jnp.float32,
    tile: int = 600,
    mesh: Mesh | None = None,
    capacity: int | None = None,
) -> TransitionSet:
    """The transitions `transition_mask(transition_database(...), thresholds)` marks, without a W × W matrix.

    Local minima of the normalised distance `max_k d_k / τ_k` of the metric the thresholds select (point cloud,
    momentum or hybrid), within each clip pair, within the thresholds, allowed as in
    `TransitionDatabase.allowed`; with their distances and floor alignments. Memory O(tile² + transitions).

    **Arguments:**

    - `positions`, `linear_momentum`, `angular_momentum`, `window`, `heading_invariant`, `joint_weights`,
        `dtype`: as for `transition_database`.
    - `thresholds`: scalar `Thresholds`; an infinite one switches its distance off (not computed).
    - `tile`: windows per tile side (memory O(tile²)).
    - `mesh`: a `jax.sharding.Mesh`: windows leaving are split into one contiguous block per device (across
        processes too, after `jax.distributed.initialize()`); the result is the same, gathered on every host.
    - `capacity`: transitions the buffer holds per device (default: 8 per window). When more are found, the
        kernel runs again with a buffer of the exact size (it counts what it could not keep).

    **Returns:**

    A `TransitionSet`, sorted by window pair.
    """
    frames = _check_clips(positions, linear_momentum, angular_momentum, window, "sparse_transitions")
    if not isinstance(tile, int) or tile < 1:
        raise ValueError(f"sparse_transitions: `tile` must be a positive int, got {tile!r}")
    tau = np.asarray([thresholds.point_cloud, thresholds.linear, thresholds.angular], dtype=np.float64)
    if tau.shape != (3,):
        raise ValueError("sparse_transitions: `thresholds` must be scalar (one configuration)")
    if np.any(np.isnan(tau)) or np.any(tau <= 0):
        raise ValueError(f"sparse_transitions: thresholds must be positive, got {tau.tolist()}")
    if not np.isfinite(tau).any():
        raise ValueError("sparse_transitions: no finite threshold, so no metric is selected")
    k = window
    x = np.concatenate([np.asarray(c) for c in positions])
    p = np.concatenate([np.asarray(c) for c in linear_momentum])
    ell = np.concatenate([np.asarray(c) for c in angular_momentum])
    devices = device_count(mesh)
    n = x.shape[0] - k + 1
    rows, cols = _tile_sizes(tile, -(-n // devices), n)
    per_device, col_count = rows * -(-n // (rows * devices)), cols * -(-n // cols)
    extra = lambda count: _Extra(**_window_fields(frames, k, count, 1, p, ell))
    extra_a, extra_b = extra(devices * per_device), extra(col_count)
    windows = sum(f - k + 1 for f in frames)
    capacity = -(-8 * windows // devices) if capacity is None else capacity
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"sparse_transitions: `capacity` must be a positive int, got {capacity!r}")
    per_row = min(8, cols)
    per_tile = min(1024, rows * per_row)
    run = functools.partial(
        _buffers,
        jnp.asarray(x),
        extra_a,
        extra_b,
        jnp.asarray(tau),
        window=k,
        joint_weights=None if joint_weights is None else jnp.asarray(joint_weights),
        dtype=dtype,
        tile=tile,
        mesh=mesh,
        heading_invariant=heading_invariant,
    )
    while True:
        buffer, count, most = run(capacity=capacity, per_tile=per_tile, per_row=per_row)
        count, most = _host(count), _host(most).max(axis=0)
        if count.max() <= capacity and most[0] <= per_tile and most[1] <= per_row:
            break
        # Sized from the exact counts; powers of two so that reruns of similar libraries share compilations.
        grow = lambda size, need: max(size, 1 << int(need - 1).bit_length())
        capacity, per_row = grow(capacity, count.max()), min(grow(per_row, most[1]), cols)
        per_tile = min(grow(per_tile, most[0]), rows * per_row)
    buffer = {name: _host(v) for name, v in buffer.items()}
    found = {name: np.concatenate([v[d, : count[d]] for d in range(devices)]) for name, v in buffer.items()}
    clip, start, _ = window_layout(frames, k)
    offsets = np.concatenate([[0], np.cumsum(frames)])
    # Concatenated window w of clip c is database window w − c (k − 1): each earlier clip boundary drops the
    # k − 1 windows that straddle it.
    kept = lambda w: w - (np.searchsorted(offsets, w, side="right") - 1) * (k - 1)
    i, j = kept(found["i"].astype(np.int64)), kept(found["j"].astype(np.int64))
    order = np.lexsort((j, i))
    take = lambda v: v[order]
    return TransitionSet(
        pairs=np.stack([i[order], j[order]], axis=1),
        point_cloud=take(found["point_cloud"]),
        linear=take(found["linear"]),
        angular=take(found["angular"]),
        score=take(found["score"]),
        alignment=Alignment(take(found["theta"]), take(found["x0"]), take(found["z0"])),
        clip=clip.astype(np.int64),
        start=start.astype(np.int64),
        clip_frames=frames,
        window=k,
    )
