import jax
import pytest
from jaxtyping import install_import_hook

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Check every jaxtyping annotation of both packages at call time (dtypes, shapes, and shape names consistent
# within a call), before anything imports them.
install_import_hook(["jaxmirror", "jaxmotion"], "beartype.beartype")

import jaxmotion  # noqa: E402


@pytest.fixture(scope="session")
def mocap_dir():
    """The motion-capture folder: the sample data shipped in the package (or $JAXMOTION_MOCAP)."""
    return jaxmotion.mocap_dir()


@pytest.fixture(scope="session")
def cmu_dir(mocap_dir):
    return mocap_dir / "cmu16"


@pytest.fixture(scope="session")
def bandai_dir(mocap_dir):
    return mocap_dir / "bandai-walk"
