import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Check every jaxtyping annotation of jaxmotion at call time (beartype), for modules imported from here on.
from jaxtyping import install_import_hook  # noqa: E402

install_import_hook("jaxmotion", "beartype.beartype")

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
