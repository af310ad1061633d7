"""The simulated camera's picture: deterministic per seed, moved by each joint except in tendon slack."""

import numpy as np
import pytest

from rig.sim import A_SETPOINTS, ArmParams, SimArm, SimCamera, SimClock, arm_shape, default_rig, in_slack, render

A = A_SETPOINTS[3]


def diff(x, y):
    return float(np.abs(x.astype(np.int16) - y.astype(np.int16)).mean())


def test_render_is_a_pure_function_of_q_and_size():
    q = {"a": 10.2, "b": -1.3}
    x, y = render(q), render(dict(q))
    assert x.shape == (330, 480, 3) and x.dtype == np.uint8
    assert np.array_equal(x, y)
    big = render(q, 1080, 720)
    assert big.shape == (720, 1080, 3)


def test_same_seed_same_frames_other_seed_other_frames_under_randomisation():
    q = {"a": 10.0, "b": 2.5}
    r = [render(q, randomize=True, rng=np.random.default_rng(s)) for s in (5, 5, 6)]
    assert np.array_equal(r[0], r[1])
    assert diff(r[0], r[2]) > 1.0
    with pytest.raises(ValueError, match="needs rng"):
        render(q, randomize=True)


def test_camera_frames_repeat_per_seed():
    def frames(seed):
        clock = SimClock()
        arm = SimArm(default_rig(), clock, seed=seed)
        cam = SimCamera(arm.state, clock, 160, 110, seed=seed, randomize=True)
        arm.servos["b"].command(3.0)
        return [cam.read().image for _ in range(5)]

    f1, f2, f3 = frames(1), frames(1), frames(2)
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2))
    assert any(not np.array_equal(a, b) for a, b in zip(f1, f3))


@pytest.mark.parametrize("b0, b1", [(-3.0, -2.9), (-1.0, -0.9), (2.5, 2.6), (4.5, 4.6)])
def test_b_changes_the_image_outside_slack(b0, b1):
    assert not in_slack({"b": b0}) and not in_slack({"b": b1})
    assert diff(render({"a": A, "b": b0}), render({"a": A, "b": b1})) > 0.05


@pytest.mark.parametrize("a0, a1", [(9.5, 9.6), (10.3, 10.4), (11.0, 11.1)])
def test_a_changes_the_operative_arm(a0, a1):
    assert diff(render({"a": a0, "b": 0.0}), render({"a": a1, "b": 0.0})) > 0.05
    s0, s1 = arm_shape({"a": a0}), arm_shape({"a": a1})
    # The operative arm bends further with a (its tendon is pulled), and the gripper moves down.
    assert s1.theta_a > s0.theta_a and s1.gripper[1] < s0.gripper[1]


def test_b_bends_the_supportive_upper_segment_only():
    s0, s1 = arm_shape({"a": A, "b": -2.0}), arm_shape({"a": A, "b": 3.0})
    assert np.allclose(s0.operative, s1.operative) and np.allclose(s0.support_lower, s1.support_lower)
    assert s0.tip_s[0] < s1.tip_s[0] - 0.1   # negative b bends left, positive right


@pytest.mark.parametrize("b0, b1", [(0.0, 1.7), (0.3, 1.2), (-3.7, -5.2), (-4.0, -4.5)])
def test_image_does_not_change_inside_slack(b0, b1):
    p = ArmParams()
    assert in_slack({"b": b0}, p) and in_slack({"b": b1}, p)
    assert np.array_equal(render({"a": A, "b": b0}), render({"a": A, "b": b1}))


def test_out_of_range_a_is_refused():
    with pytest.raises(ValueError, match="below the supportive base"):
        arm_shape({"a": 14.5})


def test_bench_sim_reports_both_sizes():
    from rig.sim.bench import run

    r = run(quick=True)
    assert r["fps_480x330"] > 0 and r["fps_1080x720"] > 0 and r["fps_480x330_randomized"] > 0 and r["cores"] == 1


# ------------------------------------------------------------------------------------------------
# Looks: the photographs' framing and arm (``look="ccr"``), the default untouched.


def test_the_default_look_is_the_default_picture():
    from rig.sim.render import LOOKS, Look, View

    q = {"a": 10.4, "b": 2.2}
    assert np.array_equal(render(q, look="default"), render(q)) and LOOKS["default"] == Look()
    assert View.of(480, 330, Look()) == View.of(480, 330)
    with pytest.raises(ValueError, match="unknown look"):
        render(q, look="nope")


def test_a_curl_that_carries_its_length_share_is_the_uniform_arc():
    import dataclasses

    from rig.sim.arm import cc_arc, operative_arc

    s = np.linspace(0.0, 0.4, 41)
    p = ArmParams()
    uniform, _ = cc_arc(np.zeros(2), p.psi_o, 1.2, p.L_o, s)
    two, ang = operative_arc(np.zeros(2), 1.2, dataclasses.replace(p, curl_len=0.3, curl_share=0.3), s)
    assert np.allclose(two, uniform, atol=1e-12) and np.allclose(ang, p.psi_o + 1.2 * s / p.L_o)
    curled, ang = operative_arc(np.zeros(2), 1.2, dataclasses.replace(p, curl_len=0.3, curl_share=0.8), s)
    assert abs(ang[12] - (p.psi_o + 0.96)) < 1e-9 and abs(ang[-1] - (p.psi_o + 1.2)) < 1e-9  # 80 % turned by s = 0.12 m
    assert np.allclose(np.diff(curled, axis=0).__pow__(2).sum(1) ** 0.5, 0.01, atol=1e-4)  # arc length kept


def test_the_ccr_look_frames_the_rig_as_the_photographs_do():
    from rig.sim.render import CCR_LOOK, View

    v, p = View.of(480, 330, CCR_LOOK), CCR_LOOK.params
    bases = v.project(np.array([p.base_o, p.base_s]))
    assert np.allclose(bases, [[96, 297], [332, 297]], atol=2.0)
    g = v.project(arm_shape({"a": A_SETPOINTS[4], "b": 0.0}, p).gripper[None])[0]
    assert np.allclose(g, [330, 257], atol=4.0)   # the photographs' gripper at a = 11.065 rad
    assert diff(render({"a": A_SETPOINTS[4], "b": 1.0}, look="ccr"), render({"a": A_SETPOINTS[4], "b": 1.0})) > 5


def test_b_zero_moves_the_slack_zones_with_the_picture():
    import dataclasses

    from rig.sim.arm import slack_zones

    p = dataclasses.replace(ArmParams(), b_zero=-0.5, b_slack=1.0, b_limit=-3.0)
    assert slack_zones(p)["b"] == [(-np.inf, -3.5), (-0.5, 0.5)]
    assert in_slack({"b": -0.4}, p) and in_slack({"b": -3.6}, p) and not in_slack({"b": 0.6}, p)
    same = [render({"a": A, "b": b}, params=p) for b in (-0.45, 0.45)]
    assert np.array_equal(*same) and diff(render({"a": A, "b": 0.6}, params=p), same[0]) > 0.05
    half = dataclasses.replace(p, r_b=p.r / 2)
    assert abs(arm_shape({"a": A, "b": 2.5}, half).theta_b - arm_shape({"a": A, "b": 2.5}, p).theta_b / 2) < 1e-12


def test_a_look_data_set_draws_its_slack_per_block_and_repeats_per_seed(tmp_path):
    from rig.dataset import Dataset
    from rig.errors import DatasetError
    from rig.sim.look_dataset import block_params, simulate_look_dataset

    s = simulate_look_dataset(tmp_path / "a", 12, block=5, seed=3)
    simulate_look_dataset(tmp_path / "b", 12, block=5, seed=3)
    assert len(s["blocks"]) == 3 and len({b["b_zero"] for b in s["blocks"]}) == 3
    a, b = Dataset(tmp_path / "a"), Dataset(tmp_path / "b")
    assert np.array_equal(a.labels(), a.labels(True)) and np.array_equal(a.labels(), b.labels())
    assert all(np.array_equal(a.image(i), b.image(i)) for i in (0, 11))
    assert set(np.round(a.labels()[:, 0], 6)) <= set(np.round(A_SETPOINTS, 6))
    p0, p1 = block_params("ccr", 3, 0), block_params("ccr", 3, 1)
    assert p0.b_zero != p1.b_zero and p0.curl_share == p1.curl_share == 0.8
    with pytest.raises(DatasetError, match="already holds"):
        simulate_look_dataset(tmp_path / "a", 3)


def test_cli_simulates_a_look_data_set_and_refuses_to_overwrite_it(tmp_path, capsys):
    from i2j.cli import main

    out = str(tmp_path / "ccr")
    assert main(["dataset", "simulate", "--look", "ccr", "--n", "4", "--block", "2", "--out", out, "--json"]) == 0
    assert '"look": "ccr"' in capsys.readouterr().out
    assert main(["dataset", "simulate", "--look", "ccr", "--n", "4", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and "Traceback" not in err
