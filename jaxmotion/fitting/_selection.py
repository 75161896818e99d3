"""Soft, differentiable selection of transitions from a distance matrix, and the expected cost it gives."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._metric import FittingProblem, MetricWeights, _metric_distance, _pair_moments


def soft_transition_weights(
    distance: Float[Array, "rows cols"],
    *,
    temperature: float,
    density: float,
    valid: Bool[Array, "rows cols"] | None = None,
) -> Float[Array, "rows cols"]:
    """A differentiable selection of transitions from a distance matrix.

    The distances are first divided by their mean over the valid candidates, so that the selection depends
    on the metric's shape and not on its overall scale (a metric cannot sharpen its choice by growing). Each
    source frame (row) then chooses its target by a softmin at `temperature`, and its soft minimum
    `m_i = -T log sum_j exp(-d_ij / T)` competes with the other rows: a logistic ramp of the same width,
    centred on the `density`-quantile of the `m_i`, keeps about a fraction `density` of the rows.
    As `temperature` goes to 0 this is the hard rule "the `density` best rows keep their best target".

    **Arguments:**

    - `distance`: `(rows, cols)` distances between source and candidate target frames.
    - `temperature`: width of the softmins, in units of the mean distance (0.02 to 0.2 is typical).
    - `density`: fraction of source frames that keep a transition, in (0, 1].
    - `valid`: which candidates exist (default all); each row needs at least one.

    **Returns:**

    Non-negative weights summing to 1, `(rows, cols)`; the expected cost of the selected transitions is
    `sum(weights * cost)`.
    """
    if distance.ndim != 2:
        raise ValueError(f"distance must be (rows, cols), got shape {distance.shape}")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    if not 0 < density <= 1:
        raise ValueError(f"density must lie in (0, 1], got {density}")
    if valid is None:
        valid = jnp.ones(distance.shape, bool)
    elif valid.shape != distance.shape:
        raise ValueError(f"valid must have the shape of distance {distance.shape}, got {valid.shape}")
    scale = jnp.sum(jnp.where(valid, distance, 0.0)) / jnp.maximum(jnp.sum(valid), 1)
    d = distance / jnp.where(scale > 0, scale, 1.0)
    logits = jnp.where(valid, -d / temperature, -jnp.inf)
    choice = jax.nn.softmax(logits, axis=1, where=valid)
    choice = jnp.where(valid, choice, 0.0)
    row_valid = jnp.any(valid, axis=1)
    soft_min = -temperature * jax.nn.logsumexp(jnp.where(valid, logits, -1e30), axis=1)
    threshold = jnp.nanquantile(jnp.where(row_valid, soft_min, jnp.nan), density)
    keep = jnp.where(row_valid, jax.nn.sigmoid((threshold - soft_min) / temperature), 0.0)
    return keep[:, None] * choice / jnp.sum(keep)


def expected_transition_cost(
    weights: "MetricWeights",
    problem: FittingProblem,
    *,
    temperature: float,
    density: float | tuple[float, ...],
) -> Float[Array, ""]:
    """The fitting loss: the expected cost of the transitions the metric selects softly.

    The candidates are laid out as a `(windows, windows)` matrix (the others invalid) for
    `soft_transition_weights`.

    **Arguments:**

    - `weights`: the metric.
    - `problem`: the data and costs.
    - `temperature`, `density`: of `soft_transition_weights`; several densities give the mean of their
        expected costs (a metric judged at several graph sizes at once).

    **Returns:**

    `sum(soft_transition_weights(distances) * cost)`, a scalar (the cost mixed over the problem's blend
    lengths where `weights` has `blend_logits`).
    """
    return _expected_cost(weights, _pair_moments(problem), problem, temperature, density)


def _expected_cost(weights, moments, problem, temperature, density):
    w = problem.start.shape[0]
    at = (problem.source, problem.target)
    distance = jnp.zeros((w, w)).at[at].set(_metric_distance(weights, moments, problem))
    valid = jnp.zeros((w, w), bool).at[at].set(True)
    densities = density if isinstance(density, tuple) else (density,)
    if not densities:
        raise ValueError("density: give at least one")
    cost = problem.candidate_cost(weights)
    total = 0.0
    for d in densities:
        selection = soft_transition_weights(distance, temperature=temperature, density=d, valid=valid)
        total = total + jnp.sum(selection[at] * cost)
    return total / len(densities)
