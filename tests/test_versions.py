"""The pinned MuJoCo pair is installed and matched, and no forbidden framework is imported."""
import pathlib
import re
from importlib import metadata

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _pins():
    text = (ROOT / "pyproject.toml").read_text()
    return {n: v for n, v in re.findall(r'"(mujoco(?:-mjx)?)==([0-9.]+)"', text)}


def test_mujoco_and_mjx_are_the_pinned_matched_pair():
    pins = _pins()
    assert set(pins) == {"mujoco", "mujoco-mjx"}
    assert pins["mujoco"] == pins["mujoco-mjx"], "mujoco and mujoco-mjx must be one release"
    assert metadata.version("mujoco") == pins["mujoco"]
    assert metadata.version("mujoco-mjx") == pins["mujoco-mjx"]
    import mujoco
    from mujoco import mjx  # noqa: F401  (the JAX backend imports)
    assert mujoco.__version__ == pins["mujoco"]


def test_package_and_envs_never_import_flax_optax_equinox():
    pat = re.compile(r"^\s*(import|from)\s+(flax|optax|equinox)\b", re.M)
    offenders = [str(p) for d in ("refhil_jax", "envs") for p in (ROOT / d).rglob("*.py")
                 if pat.search(p.read_text())]
    assert offenders == []
