"""The persistent compilation cache: a second fresh process reads the kernels back instead of compiling them."""

import json
import os
import subprocess
import sys

import jax

import jaxmotion

# A fresh process that compiles one of the toolkit's kernels and reports JAX's cache events.
SCRIPT = """
import json, jax, numpy as np
events = {}
jax.monitoring.register_event_listener(lambda name, **kw: events.__setitem__(name, events.get(name, 0) + 1))
import jaxmotion
x = np.random.default_rng(0).normal(size=(40, 5, 3)).astype(np.float32)
d = np.asarray(jaxmotion.point_cloud_distance(x, window=5))
print(json.dumps(dict(
    folder=jax.config.jax_compilation_cache_dir, d=float(d.sum()),
    hits=events.get("/jax/compilation_cache/cache_hits", 0),
    writes=events.get("/jax/compilation_cache/cache_misses", 0),
)))
"""


def fresh(env):
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True, cwd=os.getcwd()
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_reads_compilations_back_and_the_switch_turns_it_off(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != jaxmotion.NO_CACHE_ENV_VAR}
    env[jaxmotion.CACHE_DIR_ENV_VAR] = str(tmp_path / "cache")
    first, second = fresh(env), fresh(env)
    assert first["folder"] == second["folder"] == str(tmp_path / "cache")
    assert first["writes"] >= 1 and first["hits"] == 0, first
    # The second run compiles nothing that the first wrote: every such program is a hit, nothing is written.
    assert second["hits"] >= first["writes"] and second["writes"] == 0, (first, second)
    assert second["d"] == first["d"]  # the executable read back computes the same
    off = fresh(env | {jaxmotion.NO_CACHE_ENV_VAR: "1"})
    assert off["folder"] is None and off["hits"] == 0 and off["writes"] == 0, off


def test_enable_and_disable_in_process(tmp_path):
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache)
    try:
        folder = jaxmotion.enable_compilation_cache(tmp_path / "here")
        assert folder.is_dir() and jax.config.jax_compilation_cache_dir == str(folder)
        jaxmotion.disable_compilation_cache()
        assert not jax.config.jax_enable_compilation_cache
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_enable_compilation_cache", before[1])
