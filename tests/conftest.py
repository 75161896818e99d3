import os

import jax
import pytest
from jaxtyping import install_import_hook

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Check every jaxtyping annotation of jaxmirror at run time (dtypes, shapes, and shape names consistent within a
# call), before anything imports it.
install_import_hook("jaxmirror", "beartype.beartype")

import jaxmotion  # noqa: E402


@pytest.fixture(scope="session")
def mocap_dir():
    """The real motion-capture folder; skips (never in CI) with a message when it is absent."""
    try:
        return jaxmotion.mocap_dir()
    except FileNotFoundError as error:
        if os.environ.get("CI"):
            raise
        pytest.skip(str(error))


@pytest.fixture(scope="session")
def cmu_dir(mocap_dir):
    return mocap_dir / "cmu16"


@pytest.fixture(scope="session")
def bandai_dir(mocap_dir):
    return mocap_dir / "bandai-walk"
