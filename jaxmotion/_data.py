import os
import pathlib

MOCAP_ENV_VAR = "JAXMOTION_MOCAP"
# The sample clips ship inside the package (gzip-compressed), so an installed copy finds them too.
_PACKAGE_DATA = pathlib.Path(__file__).resolve().parent / "data"


def mocap_dir(override: str | os.PathLike | None = None) -> pathlib.Path:
    """Locate the folder of motion-capture clips: `cmu16/` (CMU subject 16) and `bandai-walk/` (Bandai walks).

    **Arguments:**

    - `override`: a folder given by the caller (a `--data` flag, say). Takes precedence over the
        `JAXMOTION_MOCAP` environment variable, which takes precedence over the sample data shipped in the
        package (`jaxmotion/data/`, see its README and licences).

    **Returns:**

    The folder, as a `pathlib.Path`. Raises `FileNotFoundError` naming the folder that was tried and where the
    choice came from if it does not exist.
    """
    if override is not None:
        path, origin = pathlib.Path(override), "the --data argument"
    elif os.environ.get(MOCAP_ENV_VAR):
        path, origin = pathlib.Path(os.environ[MOCAP_ENV_VAR]), f"${MOCAP_ENV_VAR}"
    else:
        path, origin = _PACKAGE_DATA, "the package's sample data"
    if not path.is_dir():
        raise FileNotFoundError(
            f"Motion-capture folder {path} (from {origin}) does not exist. It should hold cmu16/ (CMU subject 16, "
            "ASF/AMC, from mocap.cs.cmu.edu) and bandai-walk/ (Bandai-Namco-Research-Motiondataset, BVH), "
            f"plain or gzip-compressed. Set ${MOCAP_ENV_VAR} or pass --data to point at it, or unset them to use "
            "the sample data shipped with jaxmotion."
        )
    return path
