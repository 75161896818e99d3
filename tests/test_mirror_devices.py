"""jaxmirror across devices: batches of curves and points sharded over four simulated CPU devices give the
one-device results, on JAX's default (explicit) meshes and on automatic ones."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

REPO = pathlib.Path(__file__).resolve().parent.parent

SHARDED = """
import json
import equinox as eqx
import jax, jax.numpy as jnp
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
import jaxmirror as jm
from jaxmirror import rigs

camera, mirror = rigs.rig("ellipsoid", off_axis=True)
vertices = rigs.square().vertices
taus = jnp.linspace(0.0, 1.0, 120)
side = eqx.filter_jit(jm.project_curve)(camera, mirror, jm.LineSegment(vertices[0], vertices[1]), taus)
m, flow, scene, truth = side.image_points, side.image_flow, side.scene_points, side.mirror_points
# Eight curves: the scene points slid along their reflected rays, the starts perturbed, one start NaN.
scales = jnp.linspace(0.5, 2.0, 8)
scenes = truth[None] + scales[:, None, None] * (scene - truth)[None]
starts = truth[0][None] + 1e-4 * jnp.sin(jnp.arange(8.0))[:, None] * truth[0][None]
starts = starts.at[5].set(jnp.nan)
points = scenes.reshape(-1, 3)[::3]


def recover(scenes, starts):
    one = lambda s, x: jm.recover_curve(camera, taus, m, s, x, image_flow=flow, pixels=False)
    return jax.vmap(one)(scenes, starts)


def project(points):
    return jm.forward_project(camera, mirror, points)


def difference(a, b):
    # The largest difference of two results, relative to each leaf's largest finite entry.
    leaves = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    relative = lambda x, y: jnp.max(jnp.where(x == y, 0.0, jnp.abs(x - y))) / jnp.max(
        jnp.where(jnp.isfinite(y), jnp.abs(y), 0.0), initial=1.0
    )
    return max(float(relative(jnp.asarray(x, float), jnp.asarray(y, float))) for x, y in leaves)


one_recovery, one_projection = jax.jit(recover)(scenes, starts), jax.jit(project)(points)
loss = lambda mirror, points: jnp.sum(jm.forward_project(camera, mirror, points).image_points ** 2)
one_gradient = jax.grad(loss, argnums=(0, 1))(mirror, points)
report = {"devices": jax.device_count(), "valid": [bool(v) for v in one_recovery.valid[:, -1]]}
for kind in ("explicit", "auto"):
    mesh = jax.make_mesh((4,), ("batch",), axis_types=(getattr(AxisType, kind.capitalize()),))
    put = lambda a: jax.device_put(a, NamedSharding(mesh, P("batch")))
    with jax.set_mesh(mesh):
        recovery = jax.jit(recover)(put(scenes), put(starts))
        # Points through `shard_map` (each device its own tiles), and, on the automatic mesh, as they come.
        local = jax.shard_map(project, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"))
        projection = jax.jit(local)(put(points))
        plain = jax.jit(project)(put(points))
        if kind == "explicit":
            # There forward_project runs itself under shard_map: its gradient too, with respect to the
            # mirror (summed over the devices) and the points.
            gradient = jax.jit(jax.grad(loss, argnums=(0, 1)))(mirror, put(points))
    report[kind] = {
        "recovery": difference(recovery, one_recovery),
        "recovery_devices": len(recovery.mirror_points.sharding.device_set),
        "projection": difference(projection, one_projection),
        "plain_projection": difference(plain, one_projection),
        "projection_devices": len(projection.mirror_points.sharding.device_set),
        "plain_projection_devices": len(plain.mirror_points.sharding.device_set),
    }
report["explicit"]["gradient"] = difference(gradient, one_gradient)
print(json.dumps(report))
"""


def test_batches_sharded_over_four_devices_equal_one_device(tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(textwrap.dedent(SHARDED))
    # XLA reads the device count when jax starts, hence the fresh process.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, str(script)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["devices"] == 4
    # The NaN start is flagged as on one device; the other curves recovered to the end.
    assert report["valid"] == [True] * 5 + [False] + [True] * 2
    for kind in ("explicit", "auto"):
        # The curves are independent: each device integrates its own as one device does (to rounding: the
        # sharded program is compiled apart, its fusions may contract other products).
        assert report[kind]["recovery"] < 1e-13 and report[kind]["recovery_devices"] == 4, kind
        # Points are solved tile by tile, and a tile runs as long as its slowest point: other tiles, other
        # step counts, the same points to rounding.
        assert report[kind]["projection"] < 1e-13 and report[kind]["plain_projection"] < 1e-13, kind
        assert report[kind]["projection_devices"] == 4, kind
    # On the explicit mesh forward_project runs itself per device, its result sharded as its points, with
    # implicit derivatives through each device's solve (the mirror's summed over the devices).
    assert report["explicit"]["plain_projection_devices"] == 4
    assert report["explicit"]["gradient"] < 1e-12
