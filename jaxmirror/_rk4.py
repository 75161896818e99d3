"""A hand-written fixed-step fourth-order Runge–Kutta integrator over pytrees."""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
from jaxtyping import ArrayLike, Float, PyTree


def _axpy(a, x, y):
    return jtu.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(
    vector_field: Callable,
    t: ArrayLike,
    y: PyTree,
    h: ArrayLike,
    args: PyTree,
    stage_args: tuple | None = None,
) -> PyTree:
    """One classical RK4 step of `dy/dt = vector_field(t, y, args)`.

    **Arguments:**

    - `vector_field`: `(t, y, args) -> dy/dt`, a pytree of the structure of `y`.
    - `t`: the time at the start of the step.
    - `y`: the state at `t`, any pytree of arrays.
    - `h`: the step (may be negative).
    - `args`: parameters passed through to `vector_field`.
    - `stage_args`: `None`, or the arguments for the stages at `t`, `t + h/2` and `t + h` (three pytrees),
      which then replace `args`.

    **Returns:**

    The state at `t + h`.
    """
    start, middle, end = (args, args, args) if stage_args is None else stage_args
    k1 = vector_field(t, y, start)
    k2 = vector_field(t + h / 2, _axpy(h / 2, k1, y), middle)
    k3 = vector_field(t + h / 2, _axpy(h / 2, k2, y), middle)
    k4 = vector_field(t + h, _axpy(h, k3, y), end)
    return jtu.tree_map(lambda yi, a, b, c, d: yi + (h / 6) * (a + 2 * b + 2 * c + d), y, k1, k2, k3, k4)


def rk4(
    vector_field: Callable,
    y0: PyTree,
    ts: Float[ArrayLike, " n"],
    args: PyTree = None,
    *,
    steps: int = 1,
    checkpoint: bool = False,
    inputs: PyTree | Callable | None = None,
    chunk: int = 16,
) -> PyTree:
    """Integrate `dy/dt = vector_field(t, y, args)` from `ts[0]` with fixed RK4 steps, output at every `ts`.

    Each interval `[ts[i], ts[i+1]]` is split into `steps` equal RK4 steps, so the output times need not be
    uniform. The loop is a `lax.scan`, so the integration is jit-able, vmap-able and differentiable (forward
    and reverse mode) with respect to `y0`, `ts` and every array in `args` or closed over by `vector_field`.

    **Arguments:**

    - `vector_field`: `(t, y, args) -> dy/dt`, returning a pytree of the structure of `y`.
    - `y0`: the state at `ts[0]`, any pytree of arrays.
    - `ts`: the output times, shape `(n,)`, `n >= 1`, increasing or decreasing.
    - `args`: parameters passed through to `vector_field`.
    - `steps`: RK4 steps per output interval (static, `>= 1`).
    - `checkpoint`: wrap each output interval in `jax.checkpoint`, so reverse mode stores one state per
      output time instead of every stage (memory `O(n)` instead of `O(n * steps * 4)`, one more forward pass).
    - `inputs`: `None`, or a driving input known at the stage times: a pytree whose leaves have leading axes
      `(n - 1, 2 * steps + 1)`, entry `[i, j]` the input at `ts[i] + j h / 2` (`h` the step of interval `i`);
      `vector_field` then receives `(args, u)` with `u` the input at its stage. Inputs read off data by
      interpolation are best computed this way, many at once, rather than looked up inside the loop. Or a
      function `inputs(intervals)` of interval indices `(k,)` returning such a pytree with leading axes
      `(k, 2 * steps + 1)`: it is then called inside the loop for `chunk` intervals at a time, so the inputs
      are computed vectorised but never held for the whole curve (under a caller's `vmap` over many curves
      that array would be `n × batch` wide, and its memory traffic would cost more than the integration).
      The indices are consecutive, `first + arange(chunk)`, those past the last interval clamped to it: the
      last chunk's extra intervals have length zero and leave the state unchanged.
    - `chunk`: intervals per call of a callable `inputs` (static, `>= 1`); unused otherwise.

    **Returns:**

    The states at `ts`: the pytree `y0` with a leading axis of length `n` on every leaf (`ys[0] == y0`).
    """
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"rk4: `steps` must be a positive int, got {steps!r}")
    ts = jnp.asarray(ts)
    y0 = jtu.tree_map(jnp.asarray, y0)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"rk4: `ts` must have shape (n,) with n >= 1, got {ts.shape}")

    intervals = ts.shape[0] - 1
    if callable(inputs):
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
            raise ValueError(f"rk4: `chunk` must be a positive int, got {chunk!r}")
        read = inputs
    else:
        if inputs is not None:
            expected = (intervals, 2 * steps + 1)
            for leaf in jtu.tree_leaves(inputs):
                if leaf.shape[:2] != expected:
                    raise ValueError(
                        f"rk4: `inputs` leaves must have leading axes {expected}, got {leaf.shape}"
                    )
        # Inputs already in memory are one chunk, read whole: no gather.
        chunk = max(intervals, 1)
        read = lambda index: inputs

    def interval(y, xs):
        (t_start, t_end), u = xs
        h = (t_end - t_start) / steps

        def body(i, y):
            stages = None
            if u is not None:
                stages = tuple((args, jtu.tree_map(lambda a, j=j: a[2 * i + j], u)) for j in range(3))
            return rk4_step(vector_field, t_start + i * h, y, h, args, stages)

        # A single step is called directly: a loop of one iteration still costs a loop's overhead.
        return body(0, y) if steps == 1 else jax.lax.fori_loop(0, steps, body, y)

    if checkpoint:
        interval = jax.checkpoint(interval)

    def scan_body(y, xs):
        y_next = interval(y, xs)
        return y_next, y_next

    # The last chunk is padded with intervals of zero length at the final time, which leave the state as it
    # is (finite values and derivatives, unlike data read past the end); their outputs are dropped.
    chunks = -(-intervals // chunk)
    padded = jnp.concatenate([ts, jnp.full((chunks * chunk - intervals,), ts[-1], ts.dtype)])

    def chunk_body(y, first):
        index = first + jnp.arange(chunk)
        u = read(jnp.minimum(index, max(intervals - 1, 0)))
        return jax.lax.scan(scan_body, y, ((padded[index], padded[index + 1]), u))

    _, ys = jax.lax.scan(chunk_body, y0, jnp.arange(chunks) * chunk)
    ys = jtu.tree_map(lambda a: a.reshape((chunks * chunk,) + a.shape[2:])[:intervals], ys)
    return jtu.tree_map(lambda first, rest: jnp.concatenate([first[None], rest], axis=0), y0, ys)
