"""benchmarks.physics_sweep: physics settings side by side (throughput and expert outcomes)."""
import dataclasses

import numpy as np
import pytest

from benchmarks import physics_sweep as ps


def test_parse_variants_puts_the_default_first_and_rejects_bad_items():
    v = ps.parse_variants(['it2={"iterations": 2}', 'both={"iterations": 3, "ls_iterations": 3}'])
    assert v == [("default", {}), ("it2", {"iterations": 2}),
                 ("both", {"iterations": 3, "ls_iterations": 3})]
    assert ps.parse_variants([]) == [("default", {})]
    assert ps.parse_variants(['old={"env": {"finger_pairs": false}, "iterations": 3}'])[1] == (
        "old", {"env": {"finger_pairs": False}, "iterations": 3})
    for bad, msg in [("it2", "name=JSON"), ('={"iterations": 2}', "name=JSON"),
                     ("x={iterations: 2}", "not JSON"), ("x=[2]", "JSON object"),
                     ('x={"iters": 2}', "unknown physics field"),
                     ('x={"env": 3}', "task fields"),
                     ('x={"env": {"physics": {"iterations": 2}}}', "top level"),
                     ('default={"iterations": 2}', "used twice")]:
        with pytest.raises(ValueError, match=msg):
            ps.parse_variants([bad])


def test_sweep_sizes_and_bad_input_without_compiling():
    # rounds=0 and seeds=0: only the models are built; the cap and the cull change the solver's
    # size (plug_insertion: 32 contact slots by default; 68 without the cap and the cull, 13
    # box-box pairs of 4 + 16 plane; the cull to 6 pairs leaves 6 x 4 + 16)
    rows = ps.sweep("plug_insertion", ps.parse_variants(
        ['all={"max_contact_points": -1, "max_geom_pairs": -1}',
         'cull={"max_contact_points": -1, "max_geom_pairs": 6}']),
        batch=1, steps=1, rounds=0, seeds=0, policies=())
    assert [r["variant"] for r in rows] == ["default", "all", "cull"]
    assert [r["slots_rows"][0] for r in rows] == [32, 68, 40]
    assert rows[0]["slots_rows"][1] < rows[2]["slots_rows"][1] < rows[1]["slots_rows"][1]
    assert "sps" not in rows[0] and "expert" not in rows[0]
    text = ps.table(rows, (), 1)
    assert "| default | (task default) | 32 / " in text and '{"max_contact_points": -1, ' in text
    with pytest.raises(ValueError, match="policy"):
        ps.sweep("plug_insertion", [("default", {})], 1, 1, 0, 1, ("greedy",))
    with pytest.raises(ValueError, match="variants"):
        ps.sweep("plug_insertion", [("default", {})], 1, 1, 0, 0, (),
                 env_overrides={"physics": {"iterations": 2}})
    with pytest.raises(ValueError, match="start with"):
        ps.sweep("plug_insertion", [("it2", {"iterations": 2})], 1, 1, 0, 0, ())
    with pytest.raises(ValueError, match=">= 1"):
        ps.sweep("plug_insertion", [("default", {})], 0, 1, 0, 0, ())


def test_a_variant_may_change_the_task_config():
    # cable_routing's plug-finger contacts as explicit condim-4 pairs (the default) vs the plug
    # geom at condim 4 (its 20 condim-4 slots are a group of their own, under the cap of 24 or
    # 32); rows: 4 per condim-3 slot, 6 per condim-4 slot, 2 finger joint limits
    rows = ps.sweep("cable_routing", ps.parse_variants(
        ['old={"env": {"finger_pairs": false}}',
         'old32={"env": {"finger_pairs": false}, "max_contact_points": 32}']),
        batch=1, steps=1, rounds=0, seeds=0, policies=())
    assert [r["slots_rows"] for r in rows] == [(32, 24 * 4 + 8 * 6 + 2), (44, 24 * 4 + 20 * 6 + 2),
                                               (52, 32 * 4 + 20 * 6 + 2)]
    assert '| old | {"env": {"finger_pairs": false}} | 44 / 218 |' in ps.table(rows, (), 0)


def test_a_variant_may_change_the_controller(monkeypatch):
    # `"env": {"controller": {...}}` reaches that variant's env alone, over the task's default
    made = {}
    real = ps.envs.make

    def make(task, **kw):
        env = real(task, **kw)
        made[len(made)] = env.controller
        return env

    monkeypatch.setattr(ps.envs, "make", make)
    variants = ps.parse_variants(['f20={"env": {"controller": {"finger_force": 20.0}}}'])
    rows = ps.sweep("push_t", variants, batch=1, steps=1, rounds=0, seeds=0, policies=())
    assert [r["variant"] for r in rows] == ["default", "f20"]
    assert made[0].finger_force == 60.0
    assert made[1] == dataclasses.replace(made[0], finger_force=20.0)


def test_outcomes_and_differ_counts(monkeypatch):
    # the behaviour half on a cheap fake: outcomes per variant are compared seed by seed with
    # the default's (`differ`), rates and the median length of the successes are reported
    fake = {"default": (np.array([1, 1, 0, 1]), np.array([0, 0, 1, 0]), np.array([5, 7, 9, 11])),
            "v": (np.array([1, 0, 0, 0]), np.array([0, 1, 1, 0]), np.array([4, 9, 9, 9]))}
    made = {}

    def make(task, physics=None, **kw):
        made[len(made)] = physics
        return type("E", (), {"name": "v" if physics else "default",
                              "mj_model": type("M", (), {"nv": 3})()})()

    monkeypatch.setattr(ps.envs, "make", make)
    monkeypatch.setattr(ps, "solver_size", lambda env: (1, 2))
    monkeypatch.setattr(ps, "outcomes", lambda env, seeds, pols, *a: {
        p: tuple(x.astype(bool) if i < 2 else x for i, x in enumerate(fake[env.name]))
        for p in pols})
    rows = ps.sweep("t", [("default", {}), ("v", {"iterations": 2})], 1, 1, 0, 4, ("expert",))
    assert made == {0: {}, 1: {"iterations": 2}}
    d, v = rows[0]["expert"], rows[1]["expert"]
    assert (d["success"], d["unrec"], d["median_len"], d["differ"]) == (0.75, 0.25, 7.0, 0)
    assert (v["success"], v["unrec"], v["median_len"], v["differ"]) == (0.25, 0.5, 4.0, 2)
    assert "| v | {\"iterations\": 2} | 1 / 2 | - | - | 0.250 (4) | 0.500 | 2 |" in ps.table(
        rows, ("expert",), 1)
