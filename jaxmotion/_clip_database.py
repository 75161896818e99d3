"""From clips to a transition database in one call: concatenation, kinematics, momentum, all-pairs kernels."""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._body import BodyModel, body_model
from ._clips import concatenate
from ._kinematics import forward_kinematics
from ._momentum import Momentum, momentum
from ._motion import Motion
from ._transitions import TransitionDatabase, transition_database


class ClipDatabase(eqx.Module):
    """Clips of one skeleton prepared for transitions.

    **Fields:**

    - `motion`: the clips concatenated (`concatenate`), the frame order of `database`.
    - `body`: the `BodyModel` the momenta were computed with.
    - `positions`: `(T, J, 3)` joint positions of `motion` (`forward_kinematics`), metres.
    - `momentum`: the whole-body `Momentum` of `motion`.
    - `database`: the clips' `TransitionDatabase`.
    """

    motion: Motion
    body: BodyModel
    positions: Float[Array, "T J 3"]
    momentum: Momentum
    database: TransitionDatabase


def clip_database(
    motions: Sequence[Motion],
    *,
    window: int,
    body: BodyModel | None = None,
    heading_invariant: bool = True,
    dtype=jnp.float32,
) -> ClipDatabase:
    """The transition database of clips, with the kinematics and momenta it was built from.

    Kinematics and momentum run once on the concatenated clips (one compilation, not one per clip length).
    Their central differences are wrong only at the two frames where clips meet, which no window's middle
    frame (where momenta are compared) is; the results are then split back per clip for
    `transition_database`.

    **Arguments:**

    - `motions`: the clips, one skeleton and frame rate (`at_rate` brings them to one).
    - `window`: frames per window (Kovar's `k`).
    - `body`: the segment mass model (default `body_model(skeleton)`).
    - `heading_invariant`, `dtype`: as for `transition_database`.

    **Returns:**

    A `ClipDatabase`.
    """
    source = concatenate(motions)
    body = body_model(source.skeleton) if body is None else body
    positions = forward_kinematics(source)[0]
    moment = momentum(source, body)
    cuts = np.cumsum([m.num_frames for m in motions])[:-1]

    def split(x):
        return np.split(np.asarray(x), cuts)

    database = transition_database(
        split(positions),
        split(moment.linear),
        split(moment.angular),
        window=window,
        heading_invariant=heading_invariant,
        dtype=dtype,
    )
    return ClipDatabase(motion=source, body=body, positions=positions, momentum=moment, database=database)
