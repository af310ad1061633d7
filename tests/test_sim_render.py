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
