"""XLA:CPU's YNNPACK fusions, switched off when the package is imported, before JAX starts its backend.

From jaxlib 0.8.1, XLA:CPU hands some reductions and elementwise loops to YNNPACK ("ynn fusions"). On the
toolkit's kernels they are slower than XLA's own loops, to run and to compile (README, "XLA:CPU settings":
`momentum` 2.1x, `forward_kinematics` 2x, `calibrate_rig` 1.4x faster without them, compilations 10-30 %
shorter, no kernel slower). So importing jaxmotion or jaxmirror adds `--xla_cpu_experimental_ynn_fusion_type=`
(no fusion type) to `XLA_FLAGS`, unless:

- `XLA_FLAGS` already names that flag (the caller's choice stands);
- the environment variable `JAX_DIFFPHYS_KEEP_YNN` is set to anything but `""` or `"0"`;
- jaxlib is older than 0.8.1 (it has no such flag, and XLA aborts on a flag it does not know);
- JAX's backend has already started (XLA read `XLA_FLAGS` then): a process that ran a JAX computation before
  importing the toolkit keeps the fusions.

Process-wide, as the persistent compilation cache is: the caller's own programs compile without them too.
jaxmotion/_xla_flags.py and jaxmirror/_xla_flags.py are the same file: the two packages import nothing of each
other.
"""

import os

import jaxlib.version

KEEP_YNN_ENV_VAR = "JAX_DIFFPHYS_KEEP_YNN"
FLAG = "--xla_cpu_experimental_ynn_fusion_type"
# The first jaxlib whose XLA has the flag (0.8.0's has not).
FIRST_JAXLIB = (0, 8, 1)


def _jaxlib_version() -> tuple[int, ...]:
    release = jaxlib.version.__version__.split("+")[0].split(".")
    return tuple(int(part) for part in release[:3] if part.isdigit())


def switch_off_ynn_fusions() -> bool:
    """Add the flag that switches YNNPACK fusions off to `XLA_FLAGS`, where the module notes allow it.

    **Returns:**

    Whether the flag was added.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if (
        FLAG.lstrip("-") in flags
        or os.environ.get(KEEP_YNN_ENV_VAR, "") not in ("", "0")
        or _jaxlib_version() < FIRST_JAXLIB
    ):
        return False
    import jax._src.xla_bridge as xla_bridge  # public JAX cannot tell whether its backend has started

    if xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}=".strip()
    return True


# On import: the package's other modules start JAX's backend as they are imported.
SWITCHED_OFF = switch_off_ynn_fusions()
