"""benchmarks.kernel_profile: kernels, busy time and idle gaps of a compiled learner update, read
back from a JAX profiler trace."""
import json

import pytest

from benchmarks import kernel_profile as kp


def test_busy_time_is_the_union_of_the_intervals():
    # [0, 10) and [5, 12) overlap (12 ns together), [20, 21) is apart, [30, 30) is empty
    ev = [(5.0, 7.0, "b"), (0.0, 10.0, "a"), (20.0, 1.0, "c"), (30.0, 0.0, "d")]
    assert kp.busy_ns(ev) == 13.0
    assert kp.busy_ns([(0.0, 10.0, "a"), (2.0, 3.0, "b")]) == 10.0   # nested
    assert kp.busy_ns([]) == 0.0


def test_summary_per_update_groups_and_waits():
    # two updates, each: a gemm (3 ns), 1 ns idle, a fusion (2 ns), 4 ns idle before the next
    ev = []
    for u in range(2):
        t0 = 10.0 * u
        ev += [(t0, 3.0, f"gemm_fusion_dot.{u + 3}"), (t0 + 4.0, 2.0, "loop_add_fusion.12")]
    s = kp.summarise(ev, updates=2, top=5)
    assert s["kernels"] == 2.0
    assert s["busy_us"] == pytest.approx(5.0 / 1e3)
    assert s["span_us"] == pytest.approx(16.0 / 2 / 1e3)     # 0 .. 16 ns over 2 updates
    assert s["gap_us"] == pytest.approx(s["span_us"] - s["busy_us"])
    # idle time is charged to the kernel that waited: 1 ns before each add, 4 ns before the
    # second gemm; together the whole gap
    waits = {w["group"]: w for w in s["waits"]}
    assert waits["loop_add_fusion"]["us"] == pytest.approx(1e-3)
    assert waits["gemm_fusion_dot"]["us"] == pytest.approx(2e-3) and \
        waits["gemm_fusion_dot"]["per_update"] == 0.5
    assert sum(w["us"] for w in s["waits"]) == pytest.approx(s["gap_us"])
    top = {t["group"]: t for t in s["top"]}
    assert top["gemm_fusion_dot"]["per_update"] == 1.0 and top["gemm_fusion_dot"]["mean_us"] == 3e-3
    assert s["top"][0]["group"] == "gemm_fusion_dot"          # sorted by busy time
    with pytest.raises(ValueError, match="no kernel events"):
        kp.summarise([], updates=1, top=5)


def test_hlo_mix_counts_fusion_kinds_dots_and_custom_calls():
    text = ("%a = f32[2] fusion(%x), kind=kLoop, calls=%f\n"
            "%b = f32[] fusion(%x), kind=kInput, calls=%g\n"
            "%c = f32[2] fusion(%x), kind=kLoop, calls=%h\n"
            "%d = f32[2,2] dot(%x, %y)\n"
            '%e = f32[2,2] custom-call(%x), custom_call_target="__cublas$lt$matmul"\n')
    assert kp.hlo_mix(text) == {"fusions": {"kInput": 1, "kLoop": 2}, "dots": 1,
                                "custom_calls": {"__cublas$lt$matmul": 1}}
    assert kp._group("gemm_fusion_dot.3.0") == "gemm_fusion_dot"
    assert kp._group("input_reduce_fusion") == "input_reduce_fusion"


@pytest.mark.parametrize("metrics", ["stack", "sum"])
def test_profile_of_a_small_update_on_cpu(tmp_path, capsys, metrics):
    out = tmp_path / "kp.jsonl"
    hlo = tmp_path / "u.hlo"
    assert kp.main(["--variant", "hg_dagger", "--scan", "2", "--calls", "1", "--trace-calls", "1",
                    "--batch", "8", "--K", "4", "--hidden", "8,8", "--top", "4",
                    "--metrics", metrics, "--label", "tiny", "--out", str(out),
                    "--hlo-out", str(hlo)]) == 0
    (r,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert r["label"] == "tiny" and r["metrics"] == metrics and r["scan"] == 2
    assert r["updates_per_s"] > 0 and r["kernels"] > 0 and r["dots"] > 0
    assert 0 < r["busy_us"] <= r["span_us"] + 1e-9
    assert r["gap_us"] == pytest.approx(r["span_us"] - r["busy_us"])
    assert 1 <= len(r["top"]) <= 4
    assert "ENTRY" in hlo.read_text()
    assert "### tiny: hg_dagger on cpu" in capsys.readouterr().out


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        kp.main(["--unroll", "0"])
    with pytest.raises(SystemExit):
        kp.main(["--variant", "nope"])
    with pytest.raises(ValueError, match="metrics"):
        kp.profile_update("hg_dagger", 1, 1, 1, 8, 4, (8,), 4, 2, metrics="mean")


def test_config_fields_reach_the_agent_and_bad_ones_are_refused(tmp_path):
    out = tmp_path / "kp.jsonl"
    assert kp.main(["--variant", "iql_ref", "--scan", "1", "--calls", "1", "--trace-calls", "1",
                    "--batch", "8", "--K", "4", "--hidden", "8", "--top", "2", "--out", str(out),
                    "--config", '{"stage_order": "parallel"}']) == 0
    assert json.loads(out.read_text())["config"] == {"stage_order": "parallel"}
    for bad in ('{"stage_order": "jacobi"}', '{"no_such_field": 1}'):
        with pytest.raises(ValueError, match="stage_order|no_such_field"):
            kp.main(["--variant", "iql_ref", "--config", bad])
    for bad in ("[1]", "{nope"):
        with pytest.raises(SystemExit):
            kp.main(["--config", bad])


def test_learner_throughput_config_rows():
    from benchmarks import learner_throughput as lt
    args = lt.parse_args(["--config", '{"stage_order": "parallel"}', "--config", '{"rho": 0.5}'])
    assert args.config == [{"stage_order": "parallel"}, {"rho": 0.5}]
    assert lt._label("refhil", args.config[0]) == "refhil stage_order=parallel"
    for bad in ("{}", "[1]", "{nope"):
        with pytest.raises(SystemExit):
            lt.parse_args(["--config", bad])
