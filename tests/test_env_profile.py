"""`benchmarks.env_profile`: physics vs the whole env step, and the step's kernels (CPU)."""
import jax
import numpy as np
import pytest

import envs
from tests import fast_compile


def test_env_profile_times_both_programs_and_summarises_the_trace(monkeypatch):
    from benchmarks import env_profile
    base = envs.compiler_options
    monkeypatch.setattr(envs, "compiler_options",                          # few-run programs
                        lambda env=None: {**(base(env) or {}), **fast_compile.FEW_RUNS})
    env = envs.make("gear_assembly")
    # the physics program runs `steps` control steps of physics only: simulated time advances
    compiled, p0 = env_profile.physics_program(env, 2, 2)
    p = compiled(p0, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(p.time), np.asarray(p0.time) + 2 * env.control_dt,
                               atol=1e-6)
    assert np.all(np.isfinite(np.asarray(p.qpos)))
    r = env_profile.profile_env(env, batch=2, steps=2, reps=1, top=3, physics=(compiled, p0))
    assert r["env_steps_per_s"] > 0 and r["physics_steps_per_s"] > 0
    assert r["physics_share"] == pytest.approx(r["env_steps_per_s"] / r["physics_steps_per_s"])
    for by in ("by_hlo_op", "by_name"):
        s = r[by]
        assert s["kernels"] > 0 and 0 < s["busy_us"] <= s["span_us"] + 1e-6
        assert 1 <= len(s["top"]) <= 3
    text = env_profile.markdown(r)
    assert "of an env step" in text and text.count("| launches / step |") == 2
    with pytest.raises(ValueError, match="must be >= 1"):
        env_profile.profile_env(env, batch=0, steps=1)
