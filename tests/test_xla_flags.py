"""Importing either package switches XLA:CPU's YNNPACK fusions off, where that is the caller's to leave."""

import json
import os
import subprocess
import sys

import jax
import pytest

from jaxmotion import _xla_flags

# A fresh process: optionally start JAX's backend first, import the package, then compile a batched 3x3
# product summed over the bodies (`momentum`'s spin term, at its size), which XLA:CPU gives YNNPACK by default.
SCRIPT = """
import json, os, sys
import jax, jax.numpy as jnp
if sys.argv[2] == "started":
    jnp.ones(1).block_until_ready()
package = __import__(sys.argv[1])
r, w = jnp.ones((4096, 25, 3, 3)), jnp.ones((4096, 25, 3))
text = jax.jit(lambda r, w: jnp.sum(r * w[..., None, :], axis=-1).sum(1)).lower(r, w).compile().as_text()
print(json.dumps(dict(
    flags=os.environ.get("XLA_FLAGS", ""), ynn=text.count("__ynn_fusion"),
    switched=package._xla_flags.SWITCHED_OFF,
)))
"""
HAS_FLAG = _xla_flags._jaxlib_version() >= _xla_flags.FIRST_JAXLIB


def fresh(package, env, started=False):
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", _xla_flags.KEEP_YNN_ENV_VAR)}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, package, "started" if started else "fresh"],
        env=base | env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="YNNPACK fusions are XLA:CPU's")
@pytest.mark.parametrize("package", ["jaxmotion", "jaxmirror"])
def test_import_switches_ynn_fusions_off_unless_kept_or_too_late(package):
    kept = fresh(package, {_xla_flags.KEEP_YNN_ENV_VAR: "1"})
    assert not kept["switched"] and _xla_flags.FLAG not in kept["flags"]
    off = fresh(package, {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    if HAS_FLAG:
        # The program does go to YNNPACK by default, so that no fusion after the import is the switch's doing.
        assert kept["ynn"] >= 1, kept
        assert off["switched"] and off["ynn"] == 0, off
        # The caller's flags are kept, the switch added after them.
        assert off["flags"] == f"--xla_force_host_platform_device_count=2 {_xla_flags.FLAG}=", off
    else:  # an older jaxlib would abort on the flag: nothing is added
        assert not off["switched"] and _xla_flags.FLAG not in off["flags"], off
    # The backend started before the import: XLA has read its flags, so the switch leaves them alone.
    late = fresh(package, {}, started=True)
    assert not late["switched"] and late["flags"] == "", late
    # A caller who sets the flag keeps their value.
    own = f"{_xla_flags.FLAG}=LIBRARY_FUSION_TYPE_REDUCE"
    if HAS_FLAG:
        chosen = fresh(package, {"XLA_FLAGS": own})
        assert not chosen["switched"] and chosen["flags"] == own and chosen["ynn"] >= 1, chosen
