import gzip
import pathlib
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import experiments
import jaxmotion

REPO = pathlib.Path(__file__).resolve().parent.parent


def test_mocap_dir_holds_the_shipped_clips(mocap_dir):
    assert (mocap_dir / "cmu16" / "16.asf.gz").is_file()
    assert len(list((mocap_dir / "bandai-walk").glob("*.bvh.gz"))) == 16


def test_mocap_dir_defaults_to_the_package_data_and_the_variable_and_argument_override_it(
    tmp_path, monkeypatch
):
    monkeypatch.delenv(jaxmotion.MOCAP_ENV_VAR, raising=False)
    assert jaxmotion.mocap_dir() == pathlib.Path(jaxmotion.__file__).resolve().parent / "data"
    monkeypatch.setenv(jaxmotion.MOCAP_ENV_VAR, str(tmp_path / "env"))
    (tmp_path / "env").mkdir()
    assert jaxmotion.mocap_dir() == tmp_path / "env"
    assert jaxmotion.mocap_dir(tmp_path) == tmp_path


def _gunzip(source: pathlib.Path, target: pathlib.Path) -> pathlib.Path:
    with gzip.open(source, "rb") as f, open(target, "wb") as out:
        shutil.copyfileobj(f, out)
    return target


def _assert_same_motion(a, b):
    assert a.name == b.name and a.skeleton.names == b.skeleton.names and a.frame_rate == b.frame_rate
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_gzip_and_plain_files_give_identical_motions(cmu_dir, bandai_dir, tmp_path):
    plain = tmp_path / "plain"
    plain.mkdir()
    bvh = _gunzip(bandai_dir / "walk_happy_002.bvh.gz", plain / "walk_happy_002.bvh")
    amc = _gunzip(cmu_dir / "16_21.amc.gz", plain / "16_21.amc")
    _gunzip(cmu_dir / "16.asf.gz", plain / "16.asf")
    # The gzip files found the .asf.gz beside them; the plain ones the plain .asf.
    _assert_same_motion(jaxmotion.load(bandai_dir / "walk_happy_002.bvh.gz"), jaxmotion.load(bvh))
    _assert_same_motion(jaxmotion.load(cmu_dir / "16_21.amc.gz"), jaxmotion.load(amc))
    # gzip is told by its magic bytes, not its name: a compressed file called .bvh reads the same.
    disguised = tmp_path / "disguised"
    disguised.mkdir()
    shutil.copy(bandai_dir / "walk_happy_002.bvh.gz", disguised / "walk_happy_002.bvh")
    _assert_same_motion(jaxmotion.read_bvh(bvh), jaxmotion.read_bvh(disguised / "walk_happy_002.bvh"))
    # A plain AMC beside a gzip ASF finds it.
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(amc, mixed / "16_21.amc")
    shutil.copy(cmu_dir / "16.asf.gz", mixed / "16.asf.gz")
    _assert_same_motion(jaxmotion.load(amc), jaxmotion.load(mixed / "16_21.amc"))


def test_a_truncated_gzip_file_raises_motion_file_error_naming_it(bandai_dir, tmp_path):
    data = (bandai_dir / "walk_happy_002.bvh.gz").read_bytes()
    broken = tmp_path / "broken.bvh.gz"
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(jaxmotion.MotionFileError, match="broken.bvh.gz"):
        jaxmotion.load(broken)


def test_mocap_dir_override_and_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv(jaxmotion.MOCAP_ENV_VAR, str(tmp_path))
    assert jaxmotion.mocap_dir() == tmp_path
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere.*--data"):
        jaxmotion.mocap_dir(missing)


def test_every_experiment_module_is_registered():
    modules = {p.stem for p in (REPO / "experiments").glob("*.py") if not p.stem.startswith("_")}
    assert modules == set(experiments.EXPERIMENTS) | set(experiments.STANDALONE)
    assert not set(experiments.EXPERIMENTS) & set(experiments.STANDALONE)
    # the start order names each study of the main job once
    assert sorted(experiments.LONGEST_FIRST) == sorted(experiments.EXPERIMENTS)


@pytest.mark.parametrize("name", experiments.EXPERIMENTS + experiments.STANDALONE)
def test_experiment_has_help(name):
    out = subprocess.run(
        [sys.executable, "-m", f"experiments.{name}", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--quick" in out.stdout and "--out" in out.stdout


def test_both_packages_carry_the_pyproject_version_and_a_typing_marker():
    import importlib.metadata
    import tomllib

    import jaxmirror

    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    for package in (jaxmirror, jaxmotion):
        assert package.__version__ == version
        assert (pathlib.Path(package.__file__).parent / "py.typed").is_file()
    try:
        installed = importlib.metadata.version("jax-diffphys")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return
    assert installed == version
