"""A written-out Levenberg–Marquardt with implicit derivatives, shared by `calibrate_conic`, `calibrate_rig`'s
sub-problems and `conic_from_points`."""

import jax
import jax.numpy as jnp
import optimistix as optx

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
    further evaluation. Returns the solution, an `optx.RESULTS` and the steps taken (and the `aux`).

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
        m = jax.eval_shape(lambda u: residuals(u, *args), u0).shape[0]
        aux0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(evaluate, u0, *args)[2])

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
            u, r, jacobian = keep(trial, u), keep(r_new, r), keep(jacobian_new, jacobian)
            aux = jax.tree.map(keep, aux_new, aux)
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
            jnp.zeros(m, u0.dtype),
            jnp.zeros((m, p), u0.dtype),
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


# Below this ratio of the Cholesky factor's smallest to largest diagonal entry (about 1/cond(J)) the normal
# equations lose the step's digits, and a rank-deficient J needs the minimum-norm step: the SVD's.
_CHOLESKY_MIN_RATIO = 1e-6


def _gauss_newton_step(jacobian, r, grad):
    """The Gauss–Newton step `−J⁺ r`: by the normal equations (a Cholesky factor of JᵀJ, p³/3 flops after the
    m p² of the product) where J is well conditioned, else by `jnp.linalg.lstsq` (an SVD: the minimum-norm step
    of a rank-deficient J, as `lx.SVD`). For a 200-point conic fit (800 × 203) the SVD was 96 ms of each step,
    the normal equations 9 ms."""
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
    (relative to the Gauss–Newton step's length), and the model's predicted change of the cost."""
    eps = jnp.finfo(r.dtype).eps
    grad = jacobian.T @ r
    curvature = jnp.sum((jacobian @ grad) ** 2)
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
    predicted = 0.5 * (jnp.sum((jacobian @ delta + r) ** 2) - jnp.sum(r * r))
    return delta, predicted
