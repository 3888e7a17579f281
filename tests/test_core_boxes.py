"""The box helpers of ``core.validation``, each defined once: ``round_box_inward`` (the envs,
``BasePolicy.act`` and ``Policy.plan``) and ``box_inside`` (the single and the vector env)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import kcpo_gym.envs.base as env_base
import kcpo_gym.policies.base as policy_base
from kcpo_gym import policies
from kcpo_gym.core import validation
from kcpo_gym.core.validation import box_inside, round_box_inward
from kcpo_gym.policies import FeedbackController

UP, DOWN = np.float32(np.inf), np.float32(-np.inf)


@settings(max_examples=300, deadline=None)
@given(lo=st.floats(-1e6, 1e6), width=st.one_of(st.floats(1e-13, 1e-5), st.floats(1e-5, 10.0)))
def test_round_box_inward_lies_inside_and_holds_two_float32_values(lo, width):
    hi = lo + width
    if not lo < hi:  # the width vanished in float64
        hi = np.nextafter(lo, np.inf)
    # the float32 values around the box, found without the helper's arithmetic
    near = np.float32(lo)
    around = [np.nextafter(np.nextafter(near, DOWN), DOWN)]
    for _ in range(6):
        around.append(np.nextafter(around[-1], UP))
    inside = [v for v in around if lo <= float(v) <= hi]
    if len(inside) < 2 and float(around[-1]) > hi:
        with pytest.raises(ValueError, match="box holds no two float32 values"):
            round_box_inward(lo, hi)
        return
    lo_r, hi_r = round_box_inward(lo, hi)
    assert lo_r.dtype == hi_r.dtype == np.float32
    assert lo <= float(lo_r) < float(hi_r) <= hi  # inside the float64 box, two values
    assert float(np.nextafter(lo_r, DOWN)) < lo and float(np.nextafter(hi_r, UP)) > hi  # tight


def test_round_box_inward_cases():
    lo_r, hi_r = round_box_inward(np.array([[-0.1, 1.0]]), np.array([[0.3, 2.0]]))
    assert lo_r.shape == (1, 2) and lo_r.dtype == np.float32
    # float32(-0.1) < -0.1 and float32(0.3) > 0.3: both move one float32 step inwards
    assert float(lo_r[0, 0]) > -0.1 > float(np.float32(-0.1))
    assert float(hi_r[0, 0]) < 0.3 < float(np.float32(0.3))
    assert lo_r[0, 1] == 1.0 and hi_r[0, 1] == 2.0  # representable bounds stay
    with pytest.raises(ValueError, match=r"env: bounds: the box at index \[0, 1\] holds no two "
                                         r"float32 values \(lo=1.0, hi=1.000000001"):
        round_box_inward(np.array([[0.0, 1.0]]), np.array([[1.0, 1.0 + 1e-9]]), name="bounds",
                         where="env")
    # float64 keeps a float64 box as it is
    lo64, hi64 = round_box_inward(1.0, 1.0 + 1e-9, np.float64)
    assert lo64.dtype == np.float64 and (lo64, hi64) == (1.0, 1.0 + 1e-9)


def test_box_inside():
    lo, hi = box_inside(np.array([-1.0 - 1e-8, 0.0]), np.array([0.5, 1.0 + 1e-7]),
                        np.array([-1.0, -1.0]), np.array([1.0, 1.0]), name="b", where="env")
    np.testing.assert_array_equal(lo, [-1.0, 0.0])  # round-off clamped onto the outer box
    np.testing.assert_array_equal(hi, [0.5, 1.0])
    for bad in [(np.array([-1.1]), np.array([0.5])), (np.array([0.0]), np.array([1.01])),
                (np.array([1.0 + 1e-7]), np.array([1.0 + 5e-7]))]:  # outside, if only by a hair
        with pytest.raises(ValueError, match=r"env: b lo=.* must lie inside the action space"):
            box_inside(*bad, np.array([-1.0]), np.array([1.0]), name="b", where="env")
    # per-row boxes inside one outer box
    lo, hi = box_inside(np.array([[-0.5], [-1.0]]), np.array([[0.5], [1.0]]), np.array([-1.0]),
                        np.array([1.0]))
    assert lo.shape == (2, 1)


def test_one_definition_each():
    assert env_base.round_box_inward is validation.round_box_inward
    assert env_base.box_inside is validation.box_inside
    assert policy_base.round_box_inward is validation.round_box_inward
    for gone in ("_float32_inside", "round_box_inward_torch"):
        assert not hasattr(policy_base, gone)
    assert "round_box_inward" not in policy_base.__all__
    assert not hasattr(validation, "is_real_number")


def test_policies_round_through_the_helper():
    ctrl = FeedbackController("KCPO/Pendulum-v0")
    obs = {"state": np.array([1.0, 0.0, 0.0]), "u_lower": np.array([-0.1]),
           "u_upper": np.array([0.3])}
    for u in (ctrl.act(obs), ctrl.act({**obs, "state": np.array([-1.0, 0.0, 5.0])})):
        assert u.dtype == np.float32 and -0.1 <= float(u[0]) <= 0.3  # inside the float64 box
    with pytest.raises(ValueError, match=r"obs u_lower, u_upper: the box .*no two float32"):
        ctrl.act({**obs, "u_lower": np.array([1.0]), "u_upper": np.array([1.0 + 1e-9])})
    policy = policies.make("rnn", "pendulum")
    x = torch.zeros(2, 3)
    x[:, 0] = 1.0
    u = policy.plan(x, np.array([[-0.1], [0.2]]), np.array([[0.3], [0.2 + 1e-6]]))
    assert u.dtype == torch.float32
    assert (u[0].double() >= -0.1).all() and (u[0].double() <= 0.3).all()
    assert (u[1].double() >= 0.2).all() and (u[1].double() <= 0.2 + 1e-6).all()
    with pytest.raises(ValueError, match=r"rnn.plan: u_lower, u_upper: the box at index \[1, 0\] "
                                         r"holds no two float32 values"):
        policy.plan(x, np.array([[-1.0], [1.0]]), np.array([[1.0], [1.0 + 1e-9]]))
    # a float64 network resolves that box
    u64 = policy.double().plan(x.double(), np.array([[-1.0], [1.0]]),
                               np.array([[1.0], [1.0 + 1e-9]]))
    assert u64.dtype == torch.float64 and (u64[1] >= 1.0).all() and (u64[1] <= 1.0 + 1e-9).all()


HUGE = (-1e39, 1e39)  # finite in float64, ±inf in float32


def test_a_bound_float32_cannot_hold_is_refused_by_the_one_validator():
    with pytest.raises(ValueError, match=r"env: u_bounds lo must be within float32's range "
                                         r"\(\|bound\| <= 3.40282e\+38\), got \[-1e\+39\]"):
        validation.check_box(*HUGE, 1, where="env")
    with pytest.raises(ValueError, match=r"b hi must be within float32's range"):
        validation.check_box(-1.0, np.array([[1.0], [1e39]]), 1, shape=(2,), name="b")
    big = float(np.finfo(np.float32).max)  # the largest float32 is a bound like any other
    lo, hi = validation.check_box(-big, big, 1)
    assert np.isfinite(np.float32(hi)).all() and float(lo[0]) == -big


def test_rollout_closed_loop_and_plan_refuse_a_bound_float32_cannot_hold():
    from kcpo_gym.envs import system
    from kcpo_gym.envs.rollout import make_vector_env, rollout, run_closed_loop
    from kcpo_gym.leaderboard.metrics import closed_loop

    env_system = system("KCPO/Pendulum-v0")
    x0 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    ctrl = FeedbackController("KCPO/Pendulum-v0")
    with pytest.raises(ValueError, match=r"KCPO/Pendulum-v0: bounds hi must be within "
                                         r"float32's range"):
        rollout(env_system, ctrl, x0, (-1.0, 1e39), steps=2)
    with pytest.raises(ValueError, match=r"u_lower, u_upper lo must be within float32's range"):
        closed_loop(ctrl, "KCPO/Pendulum-v0", x0, np.full((2, 1), -1e39), np.ones((2, 1)),
                    steps=2)
    env = make_vector_env("KCPO/Pendulum-v0", 2)
    try:
        with pytest.raises(ValueError, match=r"options\['u_bounds'\] lo must be within float32"):
            run_closed_loop(env, ctrl, 2, seed=0, options={"u_bounds": HUGE})
    finally:
        env.close()
    policy = policies.make("rnn", "pendulum")
    x = torch.zeros(2, 3)
    x[:, 0] = 1.0
    with pytest.raises(ValueError, match=r"rnn.plan: u_lower, u_upper hi must be within "
                                         r"float32's range"):
        policy.plan(x, np.array([[-1.0], [-1.0]]), np.array([[1.0], [1e39]]))
