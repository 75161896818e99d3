"""Transitions of a whole library without its W × W matrices: computed tile by tile, kept as a list.

`transition_mask(transition_database(...), thresholds)` holds six dense W × W matrices; at 10⁵ windows they
would need about 240 GB. `sparse_transitions` computes the same transitions tile by tile: in each tile (with a
one-window halo) the point-cloud distance, the floor alignment, both momentum distances (B's momenta rotated by
the pair's θ, heading-invariant as the dense path), the normalised score `max_k d_k / τ_k` of the metric asked
for, its local minima within each clip pair (the tie rule of `local_minima`), the thresholds and the allowed
pairs (`TransitionDatabase.allowed`). The tile loop runs on the host in chunks of tiles, one compiled call per
chunk (fixed shapes, one compilation): each tile gives its transitions in a fixed number of slots, and each
chunk's are copied out into host lists that grow, while the next chunk runs. So memory is O(chunk · tile² +
transitions), and however many transitions a library has, no finished tile is computed again: only a chunk
with a tile (or a tile row) that found more than its slots runs again, with slots sized from the exact counts,
which the chunks after it keep.

Where the time goes (the 2-core CPU, `benchmarks/scale.py`): nearly all of it in the tiles; of a tile, the
matrix products are a fraction (the benchmark prints their floor), the rest is elementwise passes over the
tile's arrays (box sums, both momentum distances of both views, scores, the eight-neighbour minima, the picks),
bound by memory traffic more than by arithmetic: the pairs' rotations given to the momenta as `(a, b)/|(a, b)|`
instead of the materialised θ measured slower, not faster, for reading two arrays instead of one.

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
    _materialised,
    _momentum_rows,
    _rotation,
    _setup,
    _shift,
    _slice_clip,
    _tile_sizes,
    _Weights,
)
from ._sharding import device_count, map_row_blocks
from ._transitions import _AFTER, _BEFORE, Thresholds, normalised, window_layout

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


def _halo_tile(gate, ta: _Clip, tb: _Clip, ea: _Extra, eb: _Extra, w: _Weights, *, k, dt, heading_invariant):
    """One tile of the library against itself, with its halo: everything the minima and the picks of both
    views (the tile and its transpose) need, computed once. `gate`: true at run time, unknown when compiling
    (see `_materialised`)."""
    cos_term, sin_term, height, frame_a, frame_b = _cross_terms(ta, tb, w, k, dt)
    d = jnp.sqrt(_combine(ta.spread, tb.spread, cos_term, sin_term, height))
    out = dict(point_cloud=d, cos_term=cos_term, sin_term=sin_term, frame_a=frame_a, frame_b=frame_b)
    # Momenta are computed whatever the metric: the thresholds stay run-time values, so that one compilation
    # serves every metric and configuration. The rotation's cosine and sine, `(a, b) / |(a, b)|` without
    # trigonometry (θ itself is formed for the picked pairs only), are materialised (outputs of a conditional)
    # and shared by both momenta and both views (the transposed view's is (cos θ, −sin θ)): fused into each of
    # the four distance passes, they were formed four times per pair.
    rotation = (
        _materialised(gate, lambda a, b: _rotation(a, b)[1:], cos_term, sin_term)
        if heading_invariant
        else None
    )
    # The tile's momenta copied out component by component (O(tile)): read in place, from the (windows, 3)
    # rows of the whole library, the distance passes gathered them with a stride of 3 and did not vectorise
    # (measured: a fifth of the tile's time).
    pa, la, pb, lb = (
        x.T
        for x in _materialised(
            gate, lambda *m: tuple(x.T.astype(dt) for x in m), ea.linear, ea.angular, eb.linear, eb.angular
        )
    )
    out["linear"], out["angular"] = _momentum_rows(pa, la, rotation, pb, lb, dt=dt)
    if heading_invariant:
        # The transposed view (B's windows leaving, A's arriving, the inverse motion −θ), computed directly as
        # the dense path's mirrored matrices are, but in the tile's layout (no transposed copy).
        out["linear_t"], out["angular_t"] = _momentum_rows(
            pa, la, (rotation[0], -rotation[1]), pb, lb, dt=dt, rotated_rows=True
        )
    else:
        # Raw distances are symmetric, bit for bit.
        out["linear_t"], out["angular_t"] = out["linear"], out["angular"]
    return out


# The tie rule of `local_minima` on the transposed matrix, read in the tile's layout: neighbour (di, dj) of the
# transpose is (dj, di) here.
_BEFORE_T = tuple((dj, di) for di, dj in _BEFORE)
_AFTER_T = tuple((dj, di) for di, dj in _AFTER)


def _minima(s, clip_r, clip_c, rows, cols, transposed=False):
    """The tile centre's local minima of `s` (halo tile `(rows + 2, cols + 2)`), `local_minima`'s rule:
    strictly below the neighbours before it in row-major order, no larger than those after it; neighbours in
    another clip pair (or straddling windows, clip −1) are not compared. `transposed`: the rule of the
    transposed matrix (row-major order there), for a transposed view held in the tile's layout."""
    centre = s[1:-1, 1:-1]
    same_r, same_c = clip_r[1:-1], clip_c[1:-1]
    keep = (same_r >= 0)[:, None] & (same_c >= 0)[None, :]
    before, after = (_BEFORE_T, _AFTER_T) if transposed else (_BEFORE, _AFTER)
    for offsets, compare in ((before, jnp.less), (after, jnp.less_equal)):
        for di, dj in offsets:
            neighbour = s[1 + di : 1 + di + rows, 1 + dj : 1 + dj + cols]
            valid = (clip_r[1 + di : 1 + di + rows] == same_r)[:, None] & (
                clip_c[1 + dj : 1 + dj + cols] == same_c
            )[None, :]
            keep &= ~valid | compare(centre, neighbour)
    return keep


def _allowed(ea: _Extra, eb: _Extra, first_r, first_c, rows, cols, k, transposed=False):
    """`TransitionDatabase.allowed` on the tile centre (concatenated-window indices from `first_r`, `first_c`);
    `transposed`: of the pairs leaving at the columns' windows and arriving on the rows'."""
    i = first_r + jnp.arange(rows)
    j = first_c + jnp.arange(cols)
    cr, cc = ea.clip[1:-1], eb.clip[1:-1]
    near = (cr[:, None] == cc[None, :]) & (jnp.abs(i[:, None] - j[None, :]) <= k)
    if transposed:
        return eb.leaves[None, 1:-1] & ea.arrives[1:-1, None] & ~near, i, j
    return ea.leaves[1:-1, None] & eb.arrives[None, 1:-1] & ~near, i, j


def _first_columns(keep, count, block: int = 12):
    """Each row's first `count` kept columns, as `top_k` returns them: `(-column, column)` for the kept
    entries in increasing column order, then `(-inf, ·)`.

    In two stages of `top_k` on float32 keys (exact below 2^24): the first `count` blocks of `block` columns
    that hold a kept entry (they hold the first `count` kept columns, as each holds at least one), then the
    first `count` kept columns among those blocks: `top_k` over about a sixth of the row's entries (CPU's
    `top_k` sorts each row partially, a fifth of a tile's time over the whole row)."""
    n, m = keep.shape
    blocks = -(-m // block)
    padded = jnp.pad(keep, ((0, 0), (0, blocks * block - m))).reshape(n, blocks, block)
    occupied = jnp.any(padded, axis=2)
    order = jnp.broadcast_to(jnp.arange(blocks, dtype=jnp.float32), (n, blocks))
    block_key, first = lax.top_k(jnp.where(occupied, -order, -jnp.inf), min(count, blocks))
    candidates = jnp.take_along_axis(padded, first[:, :, None], axis=1) & jnp.isfinite(block_key)[:, :, None]
    column = (first[:, :, None] * block + jnp.arange(block)[None, None, :]).astype(jnp.float32)
    key, _ = lax.top_k(jnp.where(candidates, -column, -jnp.inf).reshape(n, -1), count)
    return key, jnp.where(jnp.isfinite(key), -key, 0).astype(jnp.int32)


def _pick(keep, fields, i, j, cos_term, sin_term, at_p, at_q, per_row, per_tile, transposed):
    """The kept entries of a tile centre, padded to `per_tile`; their count, and the most in one row.

    `top_k` on the entries' indices as float32 keys (exact below 2^24): each row's first `per_row` kept
    columns (`_first_columns`), then the first `per_tile` of those. A flat `top_k` over the tile costs several
    times more; `jnp.nonzero`'s cumsum 20 times more on a CPU, and XLA's CPU `top_k` of integer keys sorts.
    The floor translation is formed for the picked entries only.
    """
    n = keep.shape[0]
    row_counts = jnp.sum(keep, axis=1, dtype=jnp.int32)
    key, c = _first_columns(keep, per_row)
    slot = jnp.arange(n * per_row, dtype=jnp.float32).reshape(n, per_row)
    _, flat = lax.top_k(jnp.where(jnp.isfinite(key), -slot, -jnp.inf).ravel(), per_tile)
    r, c = flat // per_row, c.ravel()[flat]
    picked = {name: x[1:-1, 1:-1][r, c] for name, x in fields.items()}
    ct, st = cos_term[1:-1, 1:-1][r, c], sin_term[1:-1, 1:-1][r, c]
    (local_p, origin_p), (local_q, origin_q) = at_p, at_q
    lp, lq = local_p[1:-1][r], local_q[1:-1][c]
    theta = safe_atan2(st, ct)
    picked["theta"] = -theta if transposed else theta
    if transposed:
        # The pair (j, i), leaving at B's window: A's window carried onto B's, the inverse motion (θ negated,
        # as the dense path mirrors it).
        st, lp, lq, origin_p, origin_q = -st, lq, lp, origin_q, origin_p
        i, j, r, c = j, i, c, r
    _, cos, sin = _rotation(ct, st)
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
    b: _Clip,
    eb: _Extra,
    w: _Weights,
    tau,
    pairs,
    *,
    k,
    rows,
    cols,
    dt,
    heading_invariant,
    per_tile,
    per_row,
):
    """The library against itself on a chunk of tiles `pairs` (row tile, column tile, on and above the
    diagonal; `-1` pads the chunk).

    Returns, per tile and view (the tile, and its transpose), its transitions in `per_tile`
    slots (the first `count` filled when `count <= per_tile`), `count` and the most transitions of one row of
    the view, exact even when some did not fit, so that the chunk can be run again with larger slots."""
    halo = functools.partial(_halo_tile, w=w, k=k, dt=dt, heading_invariant=heading_invariant)

    def slice_extra(e, start, n):
        return jax.tree.map(lambda x: lax.dynamic_slice_in_dim(x, start, n), e)

    def tile(pair):
        r, c = pair[0] * rows, pair[1] * cols
        ta, tb = _slice_clip(a, r, rows + 2, k), _slice_clip(b, c, cols + 2, k)
        xa, xb = slice_extra(ea, r, rows + 2), slice_extra(eb, c, cols + 2)
        return halo(pair[0] >= 0, ta, tb, xa, xb), xa, xb

    def view(t, xa, xb, r0, c0, transposed):
        """The kept entries of the tile, or of its transposed view (rows from B, columns from A) held in the
        tile's layout."""
        d = t["point_cloud"]
        lin, ang = (t["linear_t"], t["angular_t"]) if transposed else (t["linear"], t["angular"])
        n, m = d.shape[0] - 2, d.shape[1] - 2
        # Materialised: the minima read the score at nine offsets, and fused there it was formed nine times.
        s = _materialised(r0 >= 0, lambda *distances: normalised(distances, tuple(tau)), d, lin, ang)
        allowed, i, j = _allowed(xa, xb, r0, c0, n, m, k, transposed)
        # Materialised too: the picks' keys and the row counts both read it.
        keep = _materialised(
            r0 >= 0,
            lambda s, allowed: (
                _minima(s, xa.clip, xb.clip, n, m, transposed) & (s[1:-1, 1:-1] <= 1) & allowed
            ),
            s,
            allowed,
        )
        fields = dict(point_cloud=d, linear=lin, angular=ang, score=s)
        return _pick(
            keep,
            fields,
            i,
            j,
            t["cos_term"],
            t["sin_term"],
            t["frame_a"],
            t["frame_b"],
            per_row,
            per_tile,
            transposed,
        )

    def emit(found, keep):
        (n, row_most), i, j, picked = found
        out = dict(
            i=i.astype(jnp.int32), j=j.astype(jnp.int32), **{f: picked[f].astype(dt) for f in _FLOAT_FIELDS}
        )
        return out, jnp.where(keep, n, 0), jnp.where(keep, row_most, 0)

    def step(_, pair):
        # Materialised in a conditional's branch: the halo tile feeds eight neighbour comparisons and the picks,
        # and fused into each XLA would recompute it. Padding pairs (`-1`) skip the tile and find nothing.
        real = pair[0] >= 0
        t, xa, xb = lax.cond(
            real, tile, lambda p: jax.tree.map(jnp.zeros_like, jax.eval_shape(tile, p)), pair
        )
        r0, c0 = pair[0] * rows, pair[1] * cols
        # A diagonal tile gives its entries once, from the transposed view: the dense kernel writes a diagonal
        # tile's transpose over it, so its values (to the last bit) are those of the transposed tile.
        out = [
            emit(view(t, xa, xb, r0, c0, False), real & (pair[0] != pair[1])),
            emit(view(t, xa, xb, r0, c0, True), real),
        ]
        return None, jax.tree.map(lambda *x: jnp.stack(x), *out)

    return lax.scan(step, None, pairs)[1]  # each leaf (chunk, views, ...)


@eqx.filter_jit
def _chunk(
    positions,
    extra,
    tau,
    pairs,
    *,
    window,
    joint_weights,
    dtype,
    tile,
    mesh,
    heading_invariant,
    per_tile,
    per_row,
):
    """One chunk of tiles per device (`pairs`: `(devices, chunk, 2)`): `_sparse_rows` after `_setup`
    (O(frames) work per call, against O(chunk · tile²) in the tiles). Every device holds the whole library
    (O(frames)) and its own tiles, so that the tiles on and above the diagonal (the symmetric case) are shared
    out evenly whatever the number of devices, and each tile is computed as on one device."""
    s = _setup(positions, None, window, joint_weights, None, dtype, tile, None, dense=False)
    library = jax.tree.map(lambda x: x[0], s["a"])
    kernel = functools.partial(
        _sparse_rows,
        k=s["k"],
        rows=s["rows"],
        cols=s["cols"],
        dt=s["dt"],
        heading_invariant=heading_invariant,
        per_tile=per_tile,
        per_row=per_row,
    )
    return map_row_blocks(
        lambda pairs, *shared: kernel(*shared, pairs),
        mesh,
        (pairs,),
        (library, extra, s["b"], extra, s["w"], tau),
    )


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
    chunk: int = 64,
    per_tile: int = 1024,
    per_row: int = 8,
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
    - `mesh`: a `jax.sharding.Mesh`: the tiles (those on and above the diagonal, every one the same work) are
        dealt out to its devices in turn, each device holding the whole library (O(frames)); across processes
        too, after `jax.distributed.initialize()`. Each tile is computed as on one device, and the result is
        gathered on every host (float32 matrix products may round differently under another device count,
        which can move a near-tie between neighbouring pairs). On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=N` (set before JAX
        starts) makes N devices of the cores: one device runs a tile on one core.
    - `chunk`: tiles per compiled call and device. The tile loop runs on the host in chunks of tiles (one compilation,
        fixed shapes), each chunk's transitions copied out into host buffers that grow, so the transitions'
        number never makes a finished tile run again.
    - `per_tile`, `per_row`: the slots a tile (and one of its rows) has for its transitions to start with. A
        chunk with a tile that finds more (the kernel counts what it could not keep) runs again, that chunk
        alone, with slots sized from the counts, which the chunks after it keep.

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
    size, _ = _tile_sizes(tile, n, n)
    padded = size * -(-n // size)
    extra = _Extra(**_window_fields(frames, k, padded, 1, p, ell))
    for name, value in (("chunk", chunk), ("per_tile", per_tile), ("per_row", per_row)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"sparse_transitions: `{name}` must be a positive int, got {value!r}")
    per_row = min(per_row, size)
    per_tile = min(per_tile, size * per_row)
    tiles = padded // size
    # `_setup`'s symmetric case: the tiles on and above the diagonal, dealt out to the devices in turn (every
    # tile costs the same).
    pairs = [(r, c) for r in range(tiles) for c in range(r, tiles)]
    chunk = min(chunk, -(-len(pairs) // devices))
    per_call = chunk * devices
    pairs = np.asarray(pairs + [(-1, -1)] * (-len(pairs) % per_call), dtype=np.int32)
    pairs = pairs.reshape(-1, chunk, devices, 2).transpose(0, 2, 1, 3)  # (calls, devices, chunk, 2)
    run = functools.partial(
        _chunk,
        jnp.asarray(x),
        extra,
        jnp.asarray(tau),
        window=k,
        joint_weights=None if joint_weights is None else jnp.asarray(joint_weights),
        dtype=dtype,
        tile=tile,
        mesh=mesh,
        heading_invariant=heading_invariant,
    )
    grow = lambda size, need: max(size, 1 << int(need - 1).bit_length())
    parts = {name: [] for name in _INT_FIELDS + _FLOAT_FIELDS}

    def collect(out, slots):
        """Copies a chunk's transitions to the host; False (and nothing copied) if some did not fit."""
        nonlocal per_tile, per_row
        out, count, most = out
        count, most = _host(count), _host(most)  # (devices, chunk, views)
        if count.max() > slots[0] or most.max() > slots[1]:
            # Sized from the exact counts; powers of two so that similar libraries share compilations.
            per_row = min(grow(per_row, int(most.max())), size)
            per_tile = min(grow(per_tile, int(count.max())), size * per_row)
            return False
        filled = np.arange(slots[0]) < count[..., None]
        for name in parts:
            parts[name].append(_host(out[name])[filled])
        return True

    # One chunk in flight while the previous one is copied out (JAX dispatches asynchronously).
    pending = None
    for block in [*pairs, None]:
        ahead = (
            None
            if block is None
            else (block, (per_tile, per_row), run(block, per_tile=per_tile, per_row=per_row))
        )
        if pending is not None:
            done, slots, out = pending
            while not collect(out, slots):
                slots = (per_tile, per_row)
                out = run(done, per_tile=per_tile, per_row=per_row)
        pending = ahead
    found = {name: np.concatenate(v) for name, v in parts.items()}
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
