"""A written-out Levenberg–Marquardt with implicit derivatives, shared by `calibrate_conic`, `calibrate_rig`'s
sub-problems and `conic_from_points`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from ._misc import tiny


def levenberg_marquardt(
    residuals,
    u0,
    args,
    *,
    rtol,
    atol,
    max_steps,
    value_and_jacobian=None,
    has_aux=False,
    dogleg=False,
    geodesic=False,
):
    """Levenberg–Marquardt (Marquardt's diagonal damping) on `residuals(u, *args)`, written out: one
    forward-mode pass gives the residuals and their Jacobian together at each step (`p` tangents of one
    `forward_project`), where `optx.least_squares` linearises the residuals and materialises the Jacobian
    again inside its linear solves (several passes per step). Termination is optimistix's Cauchy test on the
    step and on the cost (`atol + rtol |·|`, max norm). The solution carries implicit derivatives with respect
    to `args` (forward and reverse mode) through the optimality condition `Jᵀr = 0`, as optimistix's
    `ImplicitAdjoint` gives them. `value_and_jacobian(u, *args)` gives the residuals and their Jacobian
    (default: `jax.jacfwd` of `residuals`); with `has_aux` it gives `(r, J, aux)`, and the `aux` of the
    solution (evaluated with it, no derivatives) is returned too, so that a caller's statistics there need no
    further evaluation; with `dogleg`, the Jacobian may be a `BlockArrow` (see `block_arrow_jacobian`), whose
    steps cost O(n) instead of O(n³). Returns the solution, an `optx.RESULTS` and the steps taken (and the
    `aux`).

    With `dogleg`, the steps are optimistix's `Dogleg` instead (written out the same way): the Gauss–Newton
    step by least squares (`_gauss_newton_step`: the normal equations where J is well conditioned, else
    `jnp.linalg.lstsq`, an SVD: rank-deficient Jacobians give the minimum-norm step, as `lx.SVD`) or the
    Cauchy step, or their interpolation, within a trust region whose size is relative to
    the Gauss–Newton step (1 at the start), accepted when the cost falls by at least 1 % of the predicted
    reduction, grown 3.5× above 99 %, shrunk 4× on rejection (`optx.ClassicalTrustRegion`'s constants).

    With `geodesic`, each Levenberg–Marquardt step carries Transtrum and Sethna's geodesic acceleration
    (`geodesic_acceleration`, one more evaluation of the residuals per step): for residuals whose minimum lies
    in a long curved valley, where the straight step climbs the valley's wall and the damping keeps it to a
    fraction of the Gauss–Newton step."""

    if value_and_jacobian is None:

        def value_and_jacobian(u, *args):
            jacobian, r = jax.jacfwd(lambda v: (residuals(v, *args),) * 2, has_aux=True)(u)
            return r, jacobian

    evaluate = value_and_jacobian if has_aux else lambda u, *args: (*value_and_jacobian(u, *args), ())

    def solve(args):
        args = jax.lax.stop_gradient(args)
        p = u0.shape[0]
        r0, jacobian0, aux0 = jax.tree.map(
            lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(evaluate, u0, *args)
        )
        if isinstance(jacobian0, BlockArrow) and not dogleg:
            raise ValueError("levenberg_marquardt: a `BlockArrow` Jacobian takes `dogleg=True`")

        # One evaluation of the residuals and their Jacobian per iteration, at `trial`: the first iteration
        # evaluates the start (and counts no step), the others a step. The evaluation (a `forward_project`
        # with its Jacobian) then appears once in the program instead of twice (start and step), which halves
        # what is traced and compiled; the arithmetic is the same.
        def step(state):
            u, r, jacobian, aux, damping, k, converged, started, trial, delta, predicted = state
            r_new, jacobian_new, aux_new = evaluate(trial, *args)
            cost, cost_new = 0.5 * jnp.sum(r * r), 0.5 * jnp.sum(r_new * r_new)
            small_step = jnp.max(jnp.abs(delta) / (atol + rtol * jnp.abs(trial))) < 1
            small_change = jnp.abs(cost - cost_new) < atol + rtol * cost
            if dogleg:
                # `damping` is the trust region's size relative to the Gauss–Newton step; `predicted` the
                # model's change of the cost (negative), as in `optx.ClassicalTrustRegion`
                better = cost_new - cost <= 0.01 * predicted
                good = (cost_new - cost < 0.99 * predicted) & (predicted < 0)
                factor = jnp.where(better, jnp.where(good, 3.5, 1.0), 0.25)
                damping = jnp.where(started, damping * factor, damping)
            else:
                better = jnp.isfinite(cost_new) & (cost_new <= cost)
                damping = jnp.where(
                    started, jnp.where(better, jnp.maximum(damping / 3, 1e-12), damping * 4), damping
                )
            accept = better | ~started
            keep = lambda new, old: jnp.where(accept, new, old)
            u, r = keep(trial, u), keep(r_new, r)
            jacobian, aux = jax.tree.map(keep, (jacobian_new, aux_new), (jacobian, aux))
            # (a trial within the tolerances of the kept point stops the solve even where rounding makes it
            # no better: at a zero-residual solution the damping otherwise grows, or the trust region
            # shrinks, until rounding happens to accept)
            converged = started & small_step & small_change
            # the next trial step from the kept point
            if dogleg:
                delta, predicted = _dogleg_step(jacobian, r, damping)
            else:
                gram = jacobian.T @ jacobian
                lhs = gram + damping * jnp.diag(jnp.diagonal(gram)) + tiny(gram) * jnp.eye(p)
                delta = -jnp.linalg.solve(lhs, jacobian.T @ r)
                if geodesic:
                    moved = residuals(u + GEODESIC_H * delta, *args) - r
                    delta = delta + geodesic_acceleration(
                        lambda b: -jnp.linalg.solve(lhs, jacobian.T @ b), moved, jacobian @ delta, delta
                    )
            true = jnp.asarray(True)
            return u, r, jacobian, aux, damping, k + started, converged, true, u + delta, delta, predicted

        keep_going = lambda state: ~state[7] | (~state[6] & (state[5] < max_steps))
        init = (
            u0,
            r0,
            jacobian0,
            aux0,
            jnp.asarray(1.0 if dogleg else 1e-3, u0.dtype),
            jnp.asarray(0),
            jnp.asarray(False),
            jnp.asarray(False),
            u0,
            jnp.zeros_like(u0),
            jnp.zeros((), u0.dtype),
        )
        u, _, _, aux, _, k, converged, _, _, _, _ = jax.lax.while_loop(keep_going, step, init)
        return u, k, converged, aux

    u, k, converged, aux = solve(args)

    def optimality(u, args):
        return jax.grad(lambda v: 0.5 * jnp.sum(residuals(v, *args) ** 2))(u)

    # The solution's implicit derivatives, dx = −(∂g/∂u)⁻¹ ∂g/∂args dargs for the optimality condition
    # g = Jᵀr = 0 (what `lax.custom_root` gives), by a `custom_jvp` whose rule is traced only when the
    # solution is differentiated: `custom_root` would trace g (a reverse pass through `forward_project`) and
    # its linearisation (a second-order one) into every program, differentiated or not.
    @jax.custom_jvp
    def implicit(u, args):
        return u

    def implicit_jvp(primals, tangents):
        u, args = primals
        _, d_args = tangents
        _, rhs = jax.jvp(lambda a: optimality(u, a), (args,), (d_args,))
        linear = jax.linearize(lambda v: optimality(v, args), u)[1]
        return u, -jnp.linalg.solve(jax.jacfwd(linear)(rhs), rhs)

    implicit.defjvp(implicit_jvp)
    u = implicit(jax.lax.stop_gradient(u), args)
    result = optx.RESULTS.where(converged, optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached)
    return (u, result, k, aux) if has_aux else (u, result, k)


GEODESIC_H = 0.1


def geodesic_acceleration(solve, moved, along, delta, h=GEODESIC_H, alpha=0.75):
    """Half Transtrum and Sethna's geodesic acceleration of a Levenberg–Marquardt step `δ` (2012, "Improvements
    to the Levenberg–Marquardt algorithm for nonlinear least-squares minimization"): `a = −(JᵀJ + λD)⁻¹ Jᵀ r″`,
    with the residuals' second directional derivative along `δ` by a finite difference,
    `r″ ≈ (2/h)((r(u + hδ) − r(u))/h − Jδ)`, and `|a|` capped at `α |δ|`, so that the trial `δ + a/2` follows
    the curvature of the valley the straight step would climb out of.

    **Arguments:**

    - `solve`: `b ↦ −(JᵀJ + λD)⁻¹ Jᵀ b`, the damped solve of the step (any pytree structure of `δ`).
    - `moved`: `r(u + hδ) − r(u)`.
    - `along`: `Jδ`.
    - `delta`: the step `δ`.

    **Returns:** `a/2`, the structure of `delta`; zero where it is not finite (a point lost at `u + hδ`).
    """
    curvature = (2 / h) * (moved / h - along)
    a = solve(curvature)
    leaves_a, leaves_delta = jax.tree.leaves(a), jax.tree.leaves(delta)
    a_norm = jnp.sqrt(sum(jnp.sum(x**2) for x in leaves_a))
    delta_norm = jnp.sqrt(sum(jnp.sum(x**2) for x in leaves_delta))
    cap = 0.5 * jnp.minimum(1.0, alpha * delta_norm / jnp.maximum(a_norm, tiny(a_norm)))
    finite = jnp.isfinite(a_norm)
    return jax.tree.map(lambda x: jnp.where(finite, cap * x, 0.0), a)


class BlockArrow(eqx.Module):
    """A Jacobian whose rows fall in n blocks of q, the j-th depending only on the j-th of the first n unknowns
    (its own) and on the last s (shared): `J = [D | E]`, D block diagonal with one column `own[j]` per block,
    E the blocks `shared[j]` stacked. Residuals go with it as shape `(n, q)`.

    **Fields:**

    - `own`: ∂r_j/∂u_j, shape `(n, q)`.
    - `shared`: ∂r_j/∂u_shared, shape `(n, q, s)`.
    """

    own: Float[Array, "n q"]
    shared: Float[Array, "n q s"]


def block_arrow_jacobian(residuals, n: int):
    """`levenberg_marquardt`'s `value_and_jacobian` for residuals of block-arrow structure (`BlockArrow`):
    rows in n consecutive blocks of q, the j-th depending only on `u[j]` and on `u[n:]`.

    Since no two blocks share an own unknown, one forward-mode tangent along all of them (1 on `u[:n]`) gives
    every block's own column at once (a compressed Jacobian, Curtis, Powell and Reid's), and s more the
    shared columns: 1 + s tangents instead of n + s.

    **Arguments:**

    - `residuals`: `residuals(u, *args)`, shape `(n q,)`, block j in rows `j q … (j + 1) q − 1`.
    - `n`: the number of blocks (and of own unknowns, first in `u`).

    **Returns:** `value_and_jacobian(u, *args) ↦ (r, J)`, with r of shape `(n, q)` and J a `BlockArrow`.
    """

    def value_and_jacobian(u, *args):
        s = u.shape[0] - n
        own = jnp.concatenate([jnp.ones(n, u.dtype), jnp.zeros(s, u.dtype)])
        tangents = jnp.concatenate([own[:, None], jnp.eye(n + s, s, -n, dtype=u.dtype)], axis=1)
        compressed, r = jax.jacfwd(lambda c: (residuals(u + tangents @ c, *args),) * 2, has_aux=True)(
            jnp.zeros(1 + s, u.dtype)
        )
        q = r.shape[0] // n
        compressed = compressed.reshape(n, q, 1 + s)
        return r.reshape(n, q), BlockArrow(compressed[..., 0], compressed[..., 1:])

    return value_and_jacobian


def _mv(jacobian, v):
    """`J v`, in the layout of the residuals."""
    if isinstance(jacobian, BlockArrow):
        n = jacobian.own.shape[0]
        return jacobian.own * v[:n, None] + jacobian.shared @ v[n:]
    return jacobian @ v


def _transpose_mv(jacobian, w):
    """`Jᵀ w`, w in the layout of the residuals."""
    if isinstance(jacobian, BlockArrow):
        own = jnp.sum(jacobian.own * w, axis=-1)
        return jnp.concatenate([own, jnp.einsum("jqs,jq->s", jacobian.shared, w)])
    return jacobian.T @ w


def _block_arrow_gauss_newton_step(jacobian: BlockArrow, r: Float[Array, "n q"]) -> Float[Array, " p"]:
    """The minimum-norm Gauss–Newton step `−J⁺ r` of a `BlockArrow` J in O(n) (`jnp.linalg.lstsq` of the dense
    J, an SVD, is O(n³)): each block's own column `a_j` is projected out of its rows (`P_j = I − a_j a_jᵀ/‖a_j‖²`,
    what a QR factorisation of J's first n columns does), the shared step is the least squares of the reduced
    `(n q) × s` system `P E δ_s = −P r` (an SVD, as accurate as the dense one: no normal equations), and each
    own step follows from its block, `δ_j = −a_jᵀ(r_j + E_j δ_s)/‖a_j‖²`.

    Singular values below `jnp.linalg.lstsq`'s cut (`eps · max(m, p)` of the largest) count as zero, as
    there: a negligible own column leaves its unknown's step at zero, and a null direction w of the reduced
    system is the null direction `(−D⁺E w, w)` of J, which is projected out of the step, so that a
    rank-deficient J gives the minimum-norm step, as the dense SVD does. (J's largest singular value is taken
    as the larger of ‖E‖ and the largest ‖a_j‖: within a factor √2 of it.)

    **Arguments:**

    - `jacobian`: the `BlockArrow`, n blocks of q rows and s shared unknowns.
    - `r`: the residuals, shape `(n, q)`.

    **Returns:** the step, shape `(n + s,)`.
    """
    a, e = jacobian.own, jacobian.shared
    n, q, s = e.shape
    if n * q < s:
        raise ValueError(f"a BlockArrow of {n} blocks of {q} rows cannot determine {s} shared unknowns")
    norms2 = jnp.sum(a * a, axis=-1)
    # ‖E‖ from the largest eigenvalue of EᵀE (squaring costs the largest eigenvalue no relative accuracy)
    largest = jnp.maximum(
        jnp.sqrt(jnp.max(norms2)), jnp.sqrt(jnp.max(jnp.linalg.eigvalsh(jnp.einsum("jqs,jqt->st", e, e))))
    )
    cut = jnp.finfo(r.dtype).eps * max(n * q, n + s) * largest
    kept = norms2 > cut**2
    inverse = jnp.where(kept, 1 / jnp.where(kept, norms2, 1.0), 0.0)
    coupling = jnp.einsum("jq,jqs->js", a, e) * inverse[:, None]  # a_jᵀE_j/‖a_j‖²
    along = jnp.sum(a * r, axis=-1) * inverse  # a_jᵀr_j/‖a_j‖²
    reduced = (e - a[..., None] * coupling[:, None, :]).reshape(n * q, s)
    u, sigma, vt = jnp.linalg.svd(reduced, full_matrices=False)
    nonzero = sigma > cut
    coefficients = u.T @ (r - a * along[:, None]).reshape(-1)
    shared = -vt.T @ jnp.where(nonzero, coefficients / jnp.where(nonzero, sigma, 1.0), 0.0)
    step = jnp.concatenate([-along - coupling @ shared, shared])
    # J's null directions (−D⁺E w, w), w a null direction of the reduced system, projected out of the step
    # (none where the reduced system has full rank: the projection is then by zero)
    null = jnp.where(nonzero[:, None], 0.0, vt).T
    basis = jnp.concatenate([-coupling @ null, null])
    gram = basis.T @ basis + jnp.diag(nonzero.astype(r.dtype))
    return step - basis @ jnp.linalg.solve(gram, basis.T @ step)


# Below this ratio of the Cholesky factor's smallest to largest diagonal entry (about 1/cond(J)) the normal
# equations lose the step's digits, and a rank-deficient J needs the minimum-norm step: the SVD's.
_CHOLESKY_MIN_RATIO = 1e-6


def _gauss_newton_step(jacobian, r, grad):
    """The Gauss–Newton step `−J⁺ r`: for a `BlockArrow` by `_block_arrow_gauss_newton_step`; for a dense J by
    the normal equations (a Cholesky factor of JᵀJ, p³/3 flops after the
    m p² of the product) where J is well conditioned, else by `jnp.linalg.lstsq` (an SVD: the minimum-norm step
    of a rank-deficient J, as `lx.SVD`). For a 200-point conic fit (800 × 203) the SVD was 96 ms of each step,
    the normal equations 9 ms."""
    if isinstance(jacobian, BlockArrow):
        return _block_arrow_gauss_newton_step(jacobian, r)
    factor = jnp.linalg.cholesky(jacobian.T @ jacobian)
    diagonal = jnp.abs(jnp.diagonal(factor))
    ratio = jnp.min(diagonal) / jnp.maximum(jnp.max(diagonal), tiny(diagonal))
    well_conditioned = jnp.all(jnp.isfinite(factor)) & (ratio > _CHOLESKY_MIN_RATIO)

    def normal_equations():
        y = jax.scipy.linalg.solve_triangular(factor, grad, lower=True)
        return -jax.scipy.linalg.solve_triangular(factor.T, y, lower=False)

    return jax.lax.cond(well_conditioned, normal_equations, lambda: -jnp.linalg.lstsq(jacobian, r)[0])


def _dogleg_step(jacobian, r, size):
    """optimistix's `DoglegDescent` step for the Gauss–Newton model of ½‖r‖² at the trust region `size`
    (relative to the Gauss–Newton step's length), and the model's predicted change of the cost. `jacobian` is
    dense or a `BlockArrow` (`r` then of shape `(n, q)`)."""
    eps = jnp.finfo(r.dtype).eps
    grad = _transpose_mv(jacobian, r)
    curvature = jnp.sum(_mv(jacobian, grad) ** 2)
    scaling = jnp.where(curvature > eps, jnp.sum(grad**2) / jnp.where(curvature > eps, curvature, 1.0), 0.0)
    cauchy = -scaling * grad
    newton = _gauss_newton_step(jacobian, r, grad)
    cauchy_norm, newton_norm = jnp.linalg.norm(cauchy), jnp.linalg.norm(newton)
    radius = newton_norm * size
    scaled_cauchy = jnp.where(cauchy_norm > eps, cauchy / jnp.where(cauchy_norm > eps, cauchy_norm, 1.0), 0.0)
    # where the segment from the Cauchy point to the Newton point leaves the trust region (Nocedal & Wright 4.1)
    d = newton - cauchy
    a = jnp.sum(d * d)
    inner = jnp.dot(cauchy, d)
    b = 2 * (inner - a)
    c = cauchy_norm**2 - 2 * inner + a - radius**2
    root = jnp.sqrt(b**2 - 4 * a * c)
    t = jnp.where(b >= 0, jnp.clip(0.5 * (-b + root) / a, 1, 2), jnp.clip(2 * c / (-b - root), 1, 2))
    interpolated = cauchy + jnp.where(a > 0, t - 1, 0.0) * d  # (a = 0: the two steps coincide)
    delta = jnp.where(cauchy_norm > radius, scaled_cauchy * radius, jnp.where(size < 1, interpolated, newton))
    # (in optimistix's form, ½(‖Jδ + r‖² − ‖r‖²))
    predicted = 0.5 * (jnp.sum((_mv(jacobian, delta) + r) ** 2) - jnp.sum(r * r))
    return delta, predicted
