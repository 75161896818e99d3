import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxmirror import rk4

# A damped rotation: y' = M y has the closed form y(t) = expm(M t) y0 (scipy gives the reference).
M = np.array([[-0.3, 2.0], [-2.0, -0.3]])


def linear_field(t, y, args):
    return args @ y


def test_linear_ode_matches_matrix_exponential_at_nonuniform_times():
    y0 = np.array([1.0, -0.5])
    ts = np.array([0.0, 0.1, 0.35, 0.4, 1.0, 1.7])
    ys = rk4(linear_field, jnp.asarray(y0), jnp.asarray(ts), jnp.asarray(M), steps=200)
    reference = np.stack([scipy.linalg.expm(M * t) @ y0 for t in ts])
    np.testing.assert_allclose(ys, reference, rtol=0, atol=1e-9)
    assert np.all(ys[0] == y0)


def test_convergence_order_is_four():
    y0 = jnp.array([1.0, -0.5])
    ts = jnp.array([0.0, 2.0])
    exact = scipy.linalg.expm(M * 2.0) @ np.asarray(y0)
    errors = []
    for steps in (8, 16, 32, 64):
        ys = rk4(linear_field, y0, ts, jnp.asarray(M), steps=steps)
        errors.append(np.linalg.norm(np.asarray(ys[-1]) - exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 4.0) < 0.3), orders


def test_time_dependent_pytree_state():
    # y' = cos t, z' = -2 t z: y = sin t, z = z0 exp(-t^2); the state is a dict of two leaves.
    def field(t, state, args):
        return {"y": jnp.cos(t), "z": -2.0 * t * state["z"]}

    ts = jnp.linspace(0.0, 1.5, 7)
    out = rk4(field, {"y": 0.0, "z": jnp.array([1.0, 3.0])}, ts, steps=40)
    np.testing.assert_allclose(out["y"], np.sin(ts), atol=1e-9)
    np.testing.assert_allclose(out["z"], np.exp(-(np.asarray(ts)[:, None] ** 2)) * [1.0, 3.0], rtol=1e-8)


@pytest.mark.parametrize("steps", [1, 3])
def test_inputs_at_the_stage_times_match_the_closed_form(steps):
    # y' = cos(t) y with cos(t) given as `inputs` at the stage times: y = y0 exp(sin t).
    ts = jnp.array([0.0, 0.1, 0.35, 0.5, 0.9, 1.2])
    h = jnp.diff(ts)[:, None] / (2 * steps)
    stage_times = ts[:-1, None] + h * jnp.arange(2 * steps + 1)[None, :]
    out = rk4(lambda t, y, args: args[1] * y, 2.0, ts, steps=steps, inputs=jnp.cos(stage_times))
    np.testing.assert_allclose(out, 2.0 * np.exp(np.sin(np.asarray(ts))), rtol=1e-4 / steps**4)
    # ... and agree with the same field evaluated at t to rounding.
    direct = rk4(lambda t, y, args: jnp.cos(t) * y, 2.0, ts, steps=steps)
    np.testing.assert_allclose(out, direct, rtol=1e-14)


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("chunk", [1, 2, 4, 5, 9])
def test_inputs_read_by_chunks_equal_inputs_in_memory(steps, chunk):
    # y' = u(t) y + sin(u(t)): five intervals read `chunk` at a time (2 and 4 leave a padded last chunk, 9 is
    # longer than the curve): the same numbers as the inputs read whole.
    ts = jnp.array([0.0, 0.1, 0.35, 0.5, 0.9, 1.2])
    stage_times = ts[:-1, None] + jnp.diff(ts)[:, None] * jnp.arange(2 * steps + 1)[None, :] / (2 * steps)
    field = lambda t, y, args: args[1] * y + jnp.sin(args[1])
    table = jnp.cos(3 * stage_times)

    def run(y0, scale, inputs):
        return rk4(
            lambda t, y, args: scale * field(t, y, args), y0, ts, steps=steps, inputs=inputs, chunk=chunk
        )

    expected = run(0.5, 1.0, table)
    np.testing.assert_array_equal(run(0.5, 1.0, lambda intervals: table[intervals]), expected)
    # ... jit, vmap and both modes of differentiation agree with the inputs in memory.
    y0s = jnp.array([0.5, -1.0, 2.0])
    np.testing.assert_array_equal(
        jax.jit(jax.vmap(lambda y0: run(y0, 1.0, lambda i: table[i])))(y0s),
        np.stack([run(y0, 1.0, table) for y0 in y0s]),
    )
    for transform in (jax.grad, jax.jacfwd):
        for argnum in (0, 1):
            chunked = transform(lambda y0, s: run(y0, s, lambda i: table[i])[-1], argnums=argnum)(0.5, 1.0)
            whole = transform(lambda y0, s: run(y0, s, table)[-1], argnums=argnum)(0.5, 1.0)
            np.testing.assert_allclose(chunked, whole, rtol=1e-14)
    eps = 1e-6
    fd = (run(0.5, 1.0 + eps, table)[-1] - run(0.5, 1.0 - eps, table)[-1]) / (2 * eps)
    np.testing.assert_allclose(jax.grad(lambda s: run(0.5, s, lambda i: table[i])[-1])(1.0), fd, rtol=1e-8)


@pytest.mark.parametrize("checkpoint", [False, True])
def test_gradients_match_finite_differences(checkpoint):
    ts = jnp.linspace(0.0, 1.0, 5)

    def loss(y0, params):
        a, omega = params
        field = lambda t, y, args: jnp.array([a * y[0] + omega * y[1], -omega * y[0] + jnp.sin(t) * y[1]])
        ys = rk4(field, y0, ts, steps=7, checkpoint=checkpoint)
        return jnp.sum(ys**2 * jnp.arange(1.0, 3.0)[None, :])

    y0 = jnp.array([0.7, -0.2])
    params = jnp.array([-0.4, 1.3])
    g_y0, g_p = jax.grad(loss, argnums=(0, 1))(y0, params)
    eps = 1e-6
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        fd_y0 = (loss(y0 + e, params) - loss(y0 - e, params)) / (2 * eps)
        fd_p = (loss(y0, params + e) - loss(y0, params - e)) / (2 * eps)
        np.testing.assert_allclose(g_y0[i], fd_y0, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(g_p[i], fd_p, rtol=1e-7, atol=1e-9)


def test_jit_vmap_and_checkpoint_agree():
    ts = jnp.linspace(0.0, 1.0, 9)
    y0s = jnp.stack([jnp.array([1.0, 0.0]), jnp.array([0.0, 2.0]), jnp.array([-1.0, 0.5])])
    run = lambda y0, ck: rk4(linear_field, y0, ts, jnp.asarray(M), steps=3, checkpoint=ck)
    plain = np.stack([run(y0, False) for y0 in y0s])
    np.testing.assert_allclose(jax.jit(jax.vmap(lambda y0: run(y0, True)))(y0s), plain, rtol=1e-13)
    # Reverse mode through the checkpointed scan equals the stored one.
    g1 = jax.grad(lambda y0: jnp.sum(run(y0, False) ** 2))(y0s[0])
    g2 = jax.grad(lambda y0: jnp.sum(run(y0, True) ** 2))(y0s[0])
    np.testing.assert_allclose(g1, g2, rtol=1e-12)


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="steps"):
        rk4(linear_field, jnp.ones(2), jnp.linspace(0, 1, 3), jnp.asarray(M), steps=0)
    with pytest.raises(ValueError, match="chunk"):
        rk4(linear_field, jnp.ones(2), jnp.linspace(0, 1, 3), jnp.asarray(M), inputs=lambda i: None, chunk=0)
    # a TypeError naming `ts` where jaxtyping checks the annotation (as in the tests), else our ValueError
    with pytest.raises((ValueError, TypeError), match="ts"):
        rk4(linear_field, jnp.ones(2), jnp.ones((2, 2)), jnp.asarray(M))
