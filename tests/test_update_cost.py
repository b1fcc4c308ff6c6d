"""benchmarks.update_cost: the matmul breakdown of a traced update."""
import pytest

from benchmarks import update_cost as uc


def test_dot_breakdown_of_bc_is_one_mlp_forward_and_backward():
    # hg_dagger's update is BC on one MLP o -> h -> h -> a: 3 forward dots, 3 weight gradients,
    # 2 input gradients (none for the observation). FLOPs = 2 x rows x (fan-in x fan-out) each.
    b, o, h, a = 8, 6, 16, 3
    groups = uc.dot_breakdown("hg_dagger", obs=o, act=a, K=4, batch=b, hidden=(h, h))
    layers = 2 * b * (o * h + h * h + h * a)
    expect = 3 * layers - 2 * b * o * h
    assert sum(n for _, _, n, _ in groups) == 8
    assert sum(g for *_, g in groups) * 1e9 == pytest.approx(expect)
    assert [g for *_, g in groups] == sorted((g for *_, g in groups), reverse=True)
    # the hidden-to-hidden layer: forward, weight gradient and input gradient, 2 b h h each
    hh = [(lhs, rhs, n, g) for lhs, rhs, n, g in groups if lhs == (b, h) and rhs == (h, h)]
    assert hh and hh[0][3] * 1e9 == pytest.approx(2 * b * h * h * hh[0][2])


def test_dot_breakdown_sees_the_dots_inside_nested_jaxprs():
    # refhil's update has its losses under value_and_grad / jit / scans: far more than BC's 8
    groups = uc.dot_breakdown("refhil", obs=6, act=3, K=4, batch=8, hidden=(16, 16))
    assert sum(n for _, _, n, _ in groups) > 50


def test_negative_dots_flag_is_refused():
    with pytest.raises(SystemExit, match="--dots"):
        uc.main(["--variants", "hg_dagger", "--dots", "-1"])
