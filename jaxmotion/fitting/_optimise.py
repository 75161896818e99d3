"""Fitting a metric's weights by gradient descent on the expected transition cost."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ._metric import FittingProblem, MetricWeights, _pair_moments
from ._selection import _expected_cost


class WeightFit(eqx.Module):
    """The outcome of `fit_metric_weights`.

    **Fields:**

    - `weights`: the fitted `MetricWeights`.
    - `initial`: where the optimiser started (after the seeded perturbation).
    - `loss`: the fitting loss before each step, `(steps,)`, then `final_loss` after the last.
    - `final_loss`: scalar.
    """

    weights: MetricWeights
    initial: MetricWeights
    loss: Float[Array, " steps"]
    final_loss: Float[Array, ""]


# Adam's moment decay rates (optax's defaults, Kingma & Ba's).
ADAM_BETAS = (0.9, 0.999)
_GROUPS = {
    "joints": ("joint_logits",),
    "frames": ("frame_logits",),
    "momentum": ("momentum_logits",),
    "velocity": ("velocity_logit", "velocity_joint_logits"),
    "rank": ("rank_logits", "rank_frame_logits", "rank_joint_logits"),
    "cells": ("cell_logits",),
    "blend": ("blend_logits",),
}
# Fields whose last axis is the joints: tied joints share their entries.
_JOINT_SHAPED = ("joint_logits", "velocity_joint_logits", "rank_joint_logits", "cell_logits")


@functools.partial(jax.jit, static_argnames=("temperature", "density", "steps", "learning_rate", "fit"))
def _fit(initial, problem, tie, key, noise, *, temperature, density, steps, learning_rate, fit):
    fields = [(group, f) for group, names in _GROUPS.items() for f in names]
    present = {f for _, f in fields if getattr(initial, f) is not None}
    keys = jax.random.split(key, len(fields))
    for k, (group, field) in zip(keys, fields, strict=True):
        if group in fit and field in present:
            logits = getattr(initial, field)
            step = noise * jax.random.normal(k, logits.shape, logits.dtype)
            perturbed = logits + (step @ tie.T if field in _JOINT_SHAPED else step)
            initial = eqx.tree_at(
                lambda w, f=field: getattr(w, f), initial, jnp.where(jnp.isfinite(logits), perturbed, logits)
            )
    # The weight-free products are computed once, outside the optimisation loop.
    moments = _pair_moments(problem)

    def loss(weights, problem):
        return _expected_cost(weights, moments, problem, temperature, density)

    value_and_grad = jax.value_and_grad(loss)
    optimiser = optax.adam(learning_rate, b1=ADAM_BETAS[0], b2=ADAM_BETAS[1])
    frozen = {f for group, f in fields if group not in fit} | {"momentum_scale", "velocity_scale"}
    frozen &= present | {"momentum_scale", "velocity_scale"}

    def mask(tree):
        return eqx.tree_at(
            lambda w: [getattr(w, f) for f in sorted(frozen)],
            tree,
            [jnp.zeros_like(getattr(tree, f)) for f in sorted(frozen)],
        )

    def step(state, _):
        params, opt_state = state
        value, grad = value_and_grad(params, problem)
        # Tied joints get the mean gradient of their group, so that their logits stay equal.
        tied = [f for f in _JOINT_SHAPED if f in present]
        grad = eqx.tree_at(
            lambda w: [getattr(w, f) for f in tied], grad, [getattr(grad, f) @ tie.T for f in tied]
        )
        grad = mask(grad)
        # A zero gradient (frozen or switched-off entry) gives a zero Adam step, so -inf logits stay -inf.
        updates, opt_state = optimiser.update(grad, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    (params, _), losses = jax.lax.scan(step, (initial, optimiser.init(initial)), None, length=steps)
    return initial, params, losses, loss(params, problem)


def fit_metric_weights(
    problem: FittingProblem,
    initial: MetricWeights,
    *,
    key: PRNGKeyArray,
    steps: int = 200,
    learning_rate: float = 0.05,
    temperature: float = 0.05,
    density: float | tuple[float, ...] = 0.25,
    noise: float = 0.1,
    fit: tuple[str, ...] = ("joints", "frames", "momentum"),
    joint_groups: Int[np.ndarray, " joints"] | None = None,
) -> WeightFit:
    """Fit a metric's weights by Adam (optax) on `expected_transition_cost`.

    The optimiser works on the unconstrained logits of `MetricWeights`, so positivity and normalisation hold
    at every step. The start is `initial` with Gaussian noise of standard deviation `noise` added to the
    finite logits of the fitted groups, drawn from `key`: the same key gives the same fit.

    `joint_groups` ties joints together (say each left joint to its right one, `mirror_joint_groups`): the
    joints of one group share one weight, which divides the number of free joint weights and so the room to
    fit noise in the training clips. The start and every step keep the logits of a group equal.

    **Arguments:**

    - `problem`: the `FittingProblem`.
    - `initial`: the starting weights (`uniform_weights`, say).
    - `key`: a JAX PRNG key for the starting perturbation.
    - `steps`, `learning_rate`: of Adam (`optax.adam`, bias-corrected, `ADAM_BETAS`).
    - `temperature`, `density`: of `soft_transition_weights` (several densities: the mean of their losses).
    - `noise`: standard deviation of the starting perturbation of the logits.
    - `fit`: which groups to fit, among `"joints"`, `"frames"`, `"momentum"`, `"velocity"` (its level and,
        where `initial` has them, its joint logits, tied as the point cloud's), `"rank"` (the low-rank
        components beyond the separable one, where `initial` has them: `uniform_weights(rank=...)`) and
        `"cells"` (the full per-joint, per-frame weight, `uniform_weights(cells=True)`) and `"blend"` (the blend
        length among the problem's `blend_lengths`, `uniform_weights(blends=...)`); the others stay at
        `initial`. Naming `"rank"`, `"cells"` or `"blend"` where `initial` lacks them is an error.
    - `joint_groups`: a group label per joint (default: every joint its own group). The initial logits of a
        group must be equal (all `-inf` for switched-off joints).

    **Returns:**

    A `WeightFit`.
    """
    unknown = set(fit) - set(_GROUPS)
    if unknown or not fit:
        raise ValueError(f"fit must name some of {tuple(_GROUPS)}, got {fit}")
    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}")
    lacking = {g for g in fit if g in ("rank", "cells", "blend") and getattr(initial, _GROUPS[g][0]) is None}
    if lacking:
        raise ValueError(f"fit names {sorted(lacking)}, which `initial` does not have (see uniform_weights)")
    joints = initial.joint_logits.shape[0]
    tie = _tie_matrix(joints if joint_groups is None else joint_groups, np.asarray(initial.joint_logits))
    # One compiled call, perturbation included: every fit of one problem shape and configuration shares it.
    initial, params, losses, final = _fit(
        initial,
        problem,
        tie,
        key,
        noise,
        temperature=temperature,
        density=density,
        steps=steps,
        learning_rate=learning_rate,
        fit=tuple(sorted(fit)),
    )
    return WeightFit(weights=params, initial=initial, loss=losses, final_loss=final)


def _tie_matrix(groups, logits: np.ndarray) -> Float[Array, "joints joints"]:
    """The matrix that replaces each joint's entry by the mean over its group (identity for an int)."""
    if isinstance(groups, int):
        return jnp.eye(groups)
    groups = np.asarray(groups)
    if groups.shape != logits.shape:
        raise ValueError(f"joint_groups must have one label per joint, {logits.shape}, got {groups.shape}")
    same = groups[:, None] == groups[None, :]
    for g in np.unique(groups):
        members = logits[groups == g]
        if not (np.all(members == members[0]) or np.all(np.isneginf(members))):
            raise ValueError(f"joint_groups: the initial logits of group {g} differ: {members}")
    return jnp.asarray(same / same.sum(axis=1, keepdims=True))


def mirror_joint_groups(names: tuple[str, ...]) -> Int[np.ndarray, " joints"]:
    """Group labels that tie each left joint to its right counterpart, by name.

    Left and right are recognised as a prefix `l`/`r` or `Left`/`Right` (CMU: `lfemur`, `rfemur`) or a
    suffix `_L`/`_R`, `_l`/`_r` or `Left`/`Right` (Bandai: `UpperLeg_L`, `UpperLeg_R`); a joint whose mirrored
    name is not in `names` (`lowerback`, `Hips`) is a group of its own.

    **Arguments:**

    - `names`: the skeleton's joint names.

    **Returns:**

    `(joints,)` labels: each joint's label is the index of the first joint of its group.
    """
    index = {n: i for i, n in enumerate(names)}
    labels = np.arange(len(names))
    sides = [("l", "r"), ("Left", "Right")]
    for j, name in enumerate(names):
        mirrored = [right + name[len(left) :] for left, right in sides if name.startswith(left)]
        mirrored += [
            name[: -len(left)] + right
            for left, right in [*sides[1:], ("_L", "_R"), ("_l", "_r")]
            if name.endswith(left)
        ]
        for other in mirrored:
            if other in index:
                labels[index[other]] = j
    return labels
