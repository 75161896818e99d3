import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._body import BodyModel
from ._kinematics import _forward_kinematics_batch, _matmul, _matvec
from ._misc import host_slice, kernel_frames, pad_frames
from ._motion import Motion, local_translations
from ._rotations import matrix_to_euler, rotation_log

SCHEMES = ("central", "report")
# Euler decomposition used by the report scheme, R = Rx Ry Rz; its angle rates stand in for ω.
REPORT_EULER_ORDER = "XYZ"


class Momentum(eqx.Module):
    """Whole-body momentum of every frame, in the world frame.

    **Fields:**

    - `linear`: `(T, 3)` linear momentum `Σ mᵢ vᵢ`, kg m/s.
    - `angular`: `(T, 3)` angular momentum about the centre of mass, kg m²/s.
    - `com`: `(T, 3)` centre of mass, metres; `None` where only the momenta are known (as when
        `transition_database` compares momenta given as arrays).
    - `com_velocity`: `(T, 3)` its velocity, m/s (`linear / total mass`), or `None` likewise.
    """

    # Frame counts are not bound across fields here: `__check_init__` checks them, naming the field.
    linear: Float[Array, "_T 3"]
    angular: Float[Array, "_T 3"]
    com: Float[Array, "_T 3"] | None = None
    com_velocity: Float[Array, "_T 3"] | None = None

    def __check_init__(self):
        shape = jnp.shape(self.linear)
        for name in ("angular", "com", "com_velocity"):
            value = getattr(self, name)
            if value is not None and jnp.shape(value) != shape:
                raise ValueError(
                    f"Momentum: `{name}` must have the shape {shape} of `linear`, got {jnp.shape(value)}"
                )


def _difference_frames(scheme: str, size: int, num_frames: Array) -> tuple[Array, Array]:
    """For each of `size` frames, the later and the earlier frame whose difference gives its rate.

    `"central"`: frames t+1 and t−1 inside (second order), one-sided at the two ends. `"report"`: frames t and
    t−1 (backward); the first frame takes the second's. Frames from `num_frames` on (padding) repeat the last
    real one, so no real frame ever reads the padding.
    """
    t = jnp.minimum(jnp.arange(size), num_frames - 1)
    if scheme == "central":
        return jnp.minimum(t + 1, num_frames - 1), jnp.maximum(t - 1, 0)
    later = jnp.maximum(t, 1)
    return later, later - 1


@eqx.filter_jit
def _momentum(
    parents, rotations, offsets, root_translation, joint_translations, num_frames, dt, body, scheme
) -> Momentum:
    translations = local_translations(offsets, root_translation, joint_translations)
    positions, orientations = _forward_kinematics_batch(parents, rotations, translations)
    joints = jnp.asarray(body.joints, dtype=int)
    r = orientations[:, joints]
    centres = positions[:, joints] + _matvec(r, body.centres()[None])
    total = body.total_mass
    m = body.mass
    com = jnp.sum(m[None, :, None] * centres, axis=1) / total
    later, earlier = _difference_frames(scheme, rotations.shape[0], num_frames)
    step = ((later - earlier) * dt)[:, None, None]
    v = (centres[later] - centres[earlier]) / step
    if scheme == "central":
        # ω(t) = log(R(t+1) R(t−1)ᵀ) / 2Δt: world angular velocity from the orientations.
        omega = rotation_log(_matmul(r[later], jnp.swapaxes(r[earlier], -1, -2))) / step
    else:
        # The report's ω(t₂) = (θ(t₂) − θ(t₁)) / Δt from Euler angles, differences wrapped to (−π, π].
        theta = matrix_to_euler(r, REPORT_EULER_ORDER)
        omega = (jnp.remainder(theta[later] - theta[earlier] + jnp.pi, 2 * jnp.pi) - jnp.pi) / step
    linear = jnp.sum(m[None, :, None] * v, axis=1)
    com_velocity = linear / total
    # R I Rᵀ ω, as R (I (Rᵀ ω)).
    body_omega = _matvec(jnp.swapaxes(r, -1, -2), omega)
    spin = jnp.sum(_matvec(r, _matvec(body.inertias()[None], body_omega)), axis=1)
    lever = jnp.cross(centres - com[:, None], v - com_velocity[:, None])
    orbital = jnp.sum(m[None, :, None] * lever, axis=1)
    return Momentum(com=com, com_velocity=com_velocity, linear=linear, angular=spin + orbital)


def momentum(motion: Motion, body: BodyModel, *, scheme: str = "central") -> Momentum:
    """Centre of mass, linear momentum and angular momentum about the centre of mass of every frame.

    `p = Σ mᵢ vᵢ` and `L = Σ (Rᵢ Iᵢ Rᵢᵀ ωᵢ + mᵢ (cᵢ − c) × (vᵢ − v))` over the body's cylinders, with `cᵢ`, `vᵢ`
    the cylinder's centre and its velocity, `Rᵢ`, `ωᵢ` its orientation and world angular velocity, `c`, `v`
    the whole body's. Jitted; clips of one skeleton share a compilation when their lengths round up to the
    same power of two (at least 64 frames), as in `forward_kinematics`.

    **Arguments:**

    - `motion`: the `Motion` (at least 2 frames).
    - `body`: its `BodyModel` (see `body_model`).
    - `scheme`: `"central"` (default): central differences of positions and `ω` from the rotation logarithm of
        the orientations one frame either side, one-sided at the ends. `"report"`: as in Di Domenico's report,
        backward differences `v(t₂) = (x(t₂) − x(t₁))/Δt` and `ω` from differences of Euler angles
        (`R = Rx Ry Rz`, angle differences wrapped to (−π, π]); the first frame copies the second.

    **Returns:**

    A `Momentum`. `ValueError` for an unknown `scheme`, a single frame, or a body built for more joints.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"momentum: `scheme` must be one of {SCHEMES}, got {scheme!r}")
    if motion.num_frames < 2:
        raise ValueError(f"momentum: `motion` needs at least 2 frames, has {motion.num_frames}")
    if body.joints and max(body.joints) >= motion.skeleton.num_joints:
        raise ValueError(
            f"momentum: `body` is attached to joint {max(body.joints)}, the skeleton has {motion.skeleton.num_joints}"
        )
    frames = (motion.rotations, motion.root_translation, motion.joint_translations)
    rotations, root_translation, joint_translations = pad_frames(
        kernel_frames(motion.num_frames, *frames), *frames
    )
    out = _momentum(
        motion.skeleton.parents,
        rotations,
        motion.skeleton.offsets,
        root_translation,
        joint_translations,
        np.asarray(motion.num_frames),
        np.asarray(1.0 / motion.frame_rate),
        body,
        scheme,
    )
    real = slice(0, motion.num_frames)
    return jax.tree_util.tree_map(lambda x: host_slice(x, real), out)
