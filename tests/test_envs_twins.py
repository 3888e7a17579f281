"""Twins are declared on the system (``twin_of``), never guessed from dimensions: ``twins()``,
``Policy.check_env`` (what ``evaluate --env`` calls) and the mismatch track read the same
declarations."""

import pytest

from kcpo_gym import policies
from kcpo_gym.envs import env_ids, system, twins
from kcpo_gym.leaderboard.tracks import TRACKS
from kcpo_gym.policies import FeedbackController


def test_declared_twins():
    assert system("KCPO/CartpoleSwingUpPymunk-v0").twin_of == "KCPO/CartpoleSwingUp-v0"
    assert system("KCPO/ReacherMujoco-v0").twin_of is None
    assert system("KCPO/Reacher-v0").twin_of is None
    # both directions, ids or short names
    assert twins("KCPO/CartpoleSwingUp-v0") == ("KCPO/CartpoleSwingUpPymunk-v0",)
    assert twins("cartpole-swingup-pymunk") == ("KCPO/CartpoleSwingUp-v0",)
    # equal dimensions do not make a twin
    reacher, mujoco = system("KCPO/Reacher-v0"), system("KCPO/ReacherMujoco-v0")
    assert (reacher.n_state, reacher.n_ctrl) == (mujoco.n_state, mujoco.n_ctrl)
    assert twins("KCPO/Reacher-v0") == () and twins("KCPO/ReacherMujoco-v0") == ()
    for env_id in env_ids():
        assert env_id not in twins(env_id)
        for other in twins(env_id):
            assert env_id in twins(other)
    with pytest.raises(ValueError, match="unknown env_id 'nope'"):
        twins("nope")


def test_check_env_refuses_a_reacher_policy_on_the_mujoco_reacher():
    policy = policies.make("rnn", "KCPO/Reacher-v0")
    assert policy.check_env("reacher") == "KCPO/Reacher-v0"
    with pytest.raises(ValueError, match=r"a policy for KCPO/Reacher-v0 cannot act in "
                                         r"KCPO/ReacherMujoco-v0.*declared twin"):
        policy.check_env("KCPO/ReacherMujoco-v0")
    with pytest.raises(ValueError, match=r"KCPO/ReacherMujoco-v0 cannot act in KCPO/Reacher-v0"):
        FeedbackController("KCPO/ReacherMujoco-v0").check_env("KCPO/Reacher-v0")
    with pytest.raises(ValueError, match=r"KCPO/Reacher-v0 cannot act in KCPO/Pendulum-v0"):
        policy.check_env("pendulum")


def test_check_env_accepts_a_cartpole_policy_on_the_pymunk_twin():
    policy = policies.make("rnn", "cartpole-swingup")
    assert policy.check_env("KCPO/CartpoleSwingUpPymunk-v0") == "KCPO/CartpoleSwingUpPymunk-v0"
    assert policy.check_env("kcpo_gym:KCPO/CartpoleSwingUp-v0") == "KCPO/CartpoleSwingUp-v0"
    engine = FeedbackController("KCPO/CartpoleSwingUpPymunk-v0")
    assert engine.check_env("cartpole-swingup") == "KCPO/CartpoleSwingUp-v0"


def test_mismatch_track_reads_the_declarations():
    track = TRACKS["mismatch"]
    declared = {system(e).twin_of: e for e in env_ids() if system(e).twin_of}
    assert track.twins == declared == {"KCPO/CartpoleSwingUp-v0": "KCPO/CartpoleSwingUpPymunk-v0"}
    assert track.applies_to("KCPO/CartpoleSwingUp-v0")
    assert not track.applies_to("KCPO/Reacher-v0")
