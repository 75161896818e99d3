"""The cost of a transition, measured on the blended motion: foot contacts, foot skate, invented motion."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._misc import HORIZONTAL, safe_sqrt


@functools.partial(jax.jit, static_argnames=("feet", "dt", "height", "speed", "clip_frames"))
def foot_contacts(
    positions: Float[Array, "frames joints 3"],
    *,
    feet: tuple[int, ...],
    dt: float,
    height: float = 0.05,
    speed: float = 0.4,
    clip_frames: tuple[int, ...] | None = None,
) -> Float[Array, "frames feet"]:
    """Soft foot contacts of a clip: a foot joint is planted when it is low and horizontally still.

    The floor of each foot joint is its lowest height over the clip (clips are recorded on flat ground), so
    the contact does not depend on where the joint sits inside the foot. The contact is the product of two
    logistic ramps, of width a quarter of the thresholds, so it is differentiable.

    **Arguments:**

    - `positions`: joint positions of the whole clip, metres, Y up.
    - `feet`: indices of the foot joints (ankles, toes).
    - `dt`: seconds between frames.
    - `height`: metres above the joint's floor below which it counts as low.
    - `speed`: horizontal speed, m/s, below which it counts as still.
    - `clip_frames`: for several clips concatenated, the frames of each (each gets its own floor and
        velocities, in one compiled call); default one clip.

    **Returns:**

    Contacts in [0, 1], `(frames, len(feet))`.
    """
    if positions.ndim != 3 or positions.shape[-1] != 3 or positions.shape[0] < 2:
        raise ValueError(f"positions must be (frames >= 2, joints, 3), got {positions.shape}")
    if not feet:
        raise ValueError("feet must name at least one joint")
    if clip_frames is not None:
        if sum(clip_frames) != positions.shape[0] or min(clip_frames) < 2:
            raise ValueError(f"clip_frames {clip_frames} must be >= 2 each and sum to {positions.shape[0]}")
        cuts = np.cumsum((0, *clip_frames))
        return jnp.concatenate(
            [
                foot_contacts(positions[a:b], feet=feet, dt=dt, height=height, speed=speed)
                for a, b in zip(cuts[:-1], cuts[1:], strict=True)
            ]
        )
    foot = positions[:, jnp.asarray(feet)]
    y = foot[..., 1]
    horizontal = foot[..., jnp.asarray(HORIZONTAL)]
    velocity = jnp.gradient(horizontal, dt, axis=0)
    v = safe_sqrt(jnp.sum(velocity**2, axis=-1))
    low = jax.nn.sigmoid((jnp.min(y, axis=0, keepdims=True) + height - y) / (0.25 * height))
    still = jax.nn.sigmoid((speed - v) / (0.25 * speed))
    return low * still


class TransitionWindow(eqx.Module):
    """One motion over the frames of a transition: the frame before the blend, the blend, the frame after.

    **Fields:**

    - `positions`: joint positions in metres, `(frames, joints, 3)`, Y up.
    - `linear`: whole-body linear momentum per frame, kg m/s, `(frames, 3)`.
    - `angular`: whole-body angular momentum about the centre of mass per frame, kg m²/s, `(frames, 3)`.
    - `contact`: soft foot-contact indicators in [0, 1] per frame, `(frames, feet)` (see `foot_contacts`).
    """

    positions: Float[Array, "*batch frames joints 3"]
    linear: Float[Array, "*batch frames 3"]
    angular: Float[Array, "*batch frames 3"]
    contact: Float[Array, "*batch frames feet"]

    def __check_init__(self):
        frames = self.positions.shape[-3]
        if self.positions.shape[-1] != 3:
            raise ValueError(f"positions must end in 3 coordinates, got shape {self.positions.shape}")
        for name in ("linear", "angular", "contact"):
            if getattr(self, name).shape[-2] != frames:
                raise ValueError(
                    f"{name} must have {frames} frames like positions, got {getattr(self, name).shape}"
                )
        if frames < 3:
            raise ValueError(
                f"a transition window needs at least 3 frames (before, blend, after), got {frames}"
            )


class TransitionCost(eqx.Module):
    """The terms of the cost of a transition after blending (each a scalar, or batched).

    **Fields:**

    - `skate`: metres that contact feet slide horizontally during the blend.
    - `acceleration`: root-mean-square excess joint acceleration, m/s².
    - `linear`: root-mean-square excess rate of linear momentum per unit body mass, m/s² (N/kg).
    - `angular`: root-mean-square excess rate of angular momentum per unit body mass, m²/s² (N m/kg).

    An instance of positive values also serves as the scales of `total`.
    """

    skate: Float[ArrayLike, "*batch"]
    acceleration: Float[ArrayLike, "*batch"]
    linear: Float[ArrayLike, "*batch"]
    angular: Float[ArrayLike, "*batch"]

    def total(self, scales: "TransitionCost") -> Float[Array, "*batch"]:
        """The dimensionless total: the sum of the four terms, each divided by its scale.

        **Arguments:**

        - `scales`: a `TransitionCost` of positive scalars (for instance `cost_scales` of a training set).

        **Returns:**

        The total cost, of the batch shape of `self`.
        """
        return (
            self.skate / scales.skate
            + self.acceleration / scales.acceleration
            + self.linear / scales.linear
            + self.angular / scales.angular
        )


def transition_cost(
    blend: TransitionWindow,
    a: TransitionWindow,
    b: TransitionWindow,
    *,
    alpha: Float[Array, " frames"],
    dt: float,
    feet: tuple[int, ...],
    mass: float | Float[Array, ""],
) -> TransitionCost:
    """The cost of one transition, measured on the blended motion against the two motions it blends.

    All three windows cover the same `k + 2` frames: the frame before the blend, the `k` blended frames and the
    frame after it. `a` is the source clip over those frames, `b` the (floor-aligned) target clip, `blend`
    the motion that is played: `a`'s first frame, the blend, `b`'s last frame (its `contact` is not used). `alpha` is `a`'s blend
    weight (1 on the first frame, 0 on the last).

    A good transition is one that the viewer cannot tell from captured motion. Blending two motions
    linearly gives, on every frame, the blend of their accelerations plus terms that come only from their
    mismatch: `2 α' (v_a - v_b) + α'' (x_a - x_b)`. So the blend's acceleration minus the `alpha`-blend
    of the sources' accelerations is exactly the motion that the transition invents; its size is the
    `acceleration` term. The same excess in the rate of whole-body linear and angular momentum is the
    external force and torque (per kilogram) that the invented motion needs and that nobody applies: the
    `linear` and `angular` terms. The most visible artefact, a planted foot that slides, is the `skate`
    term: the horizontal path length of each foot joint during the blend, weighted by its contact (the
    `alpha`-blend of the contacts in the two sources). Each term is zero when the two windows agree.

    Derivatives are central differences: the accelerations and momentum rates cover the `k` blended frames.

    **Arguments:**

    - `blend`, `a`, `b`: `TransitionWindow`s of the same shape.
    - `alpha`: weight of `a` per frame, `(k + 2,)`.
    - `dt`: seconds between frames.
    - `feet`: indices of the foot joints whose contact `blend.contact`, `a.contact`, `b.contact` describe.
    - `mass`: body mass in kilograms.

    **Returns:**

    A `TransitionCost` of scalars.
    """
    frames = blend.positions.shape[0]
    for name, window in (("a", a), ("b", b)):
        if window.positions.shape != blend.positions.shape or window.contact.shape != blend.contact.shape:
            raise ValueError(f"{name} must have the shapes of blend, got {window.positions.shape}")
    if alpha.shape != (frames,):
        raise ValueError(f"alpha must have shape ({frames},), got {alpha.shape}")
    if blend.contact.shape[-1] != len(feet):
        raise ValueError(f"contacts describe {blend.contact.shape[-1]} feet but feet names {len(feet)}")
    inner = alpha[1:-1]

    def second_difference(x):
        return (x[2:] - 2 * x[1:-1] + x[:-2]) / dt**2

    def first_difference(x):
        return (x[2:] - x[:-2]) / (2 * dt)

    def excess(derivative, field, weight):
        made = derivative(field(blend))
        expected = weight * derivative(field(a)) + (1 - weight) * derivative(field(b))
        return jnp.sum((made - expected) ** 2, axis=-1)

    acceleration = safe_sqrt(jnp.mean(excess(second_difference, lambda w: w.positions, inner[:, None, None])))
    linear = safe_sqrt(jnp.mean(excess(first_difference, lambda w: w.linear, inner[:, None]))) / mass
    angular = safe_sqrt(jnp.mean(excess(first_difference, lambda w: w.angular, inner[:, None]))) / mass

    foot = blend.positions[:, jnp.asarray(feet)][..., jnp.asarray(HORIZONTAL)]
    step = safe_sqrt(jnp.sum((foot[1:] - foot[:-1]) ** 2, axis=-1))
    contact = alpha[:, None] * a.contact + (1 - alpha[:, None]) * b.contact
    skate = jnp.sum(0.5 * (contact[1:] + contact[:-1]) * step)
    return TransitionCost(skate=skate, acceleration=acceleration, linear=linear, angular=angular)


def cost_scales(costs: TransitionCost, valid: Bool[Array, "*batch"] | None = None) -> TransitionCost:
    """Scales that make the terms of `TransitionCost.total` comparable: the median of each term.

    Fixed on a training set and reused on test sets, so that totals stay comparable across data sets.

    **Arguments:**

    - `costs`: a batched `TransitionCost` of candidate transitions.
    - `valid`: which entries to use (default all).

    **Returns:**

    A `TransitionCost` of positive scalars (a term that is zero everywhere gets scale 1).
    """

    def median(x):
        x = jnp.where(valid, x, jnp.nan) if valid is not None else x
        m = jnp.nanmedian(x)
        return jnp.where(m > 0, m, 1.0)

    return jax.tree.map(median, costs)
