"""ARCHITECTURE's recipe for a fifth env, followed exactly: one module, one ENV_MODULES entry.

Registration, ``system(id)``, short names, the native vector env, the expert (its settings live
on the system) and dataset generation must all pick it up with no other change.
"""

import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import kcpo_gym.envs as envs

TOY_MODULE = textwrap.dedent('''
    """A damped double integrator: the toy fifth env of the recipe test."""

    import numpy as np

    from kcpo_gym.envs.base import BoxConstrainedEnv
    from kcpo_gym.envs.system import ControlSystem
    from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

    DT = 0.1


    def toy_dynamics(xp, x, u):
        pos, vel = xp.unstack(x, axis=-1)
        (force,) = xp.unstack(u, axis=-1)
        vel_next = 0.9 * vel + DT * force
        return xp.stack([pos + DT * vel_next, vel_next], axis=-1)


    def sample_toy_states(rng, n):
        return rng.uniform(-1.0, 1.0, size=(n, 2))


    def toy_feedback(state, u_lower, u_upper, goal):
        return -(2.0 * state[:, :1] + 1.0 * state[:, 1:])


    SYSTEM = ControlSystem(
        env_id="KCPO/Toy-v0", short_name="toy", n_state=2, n_ctrl=1, dt=DT,
        max_episode_steps=50, state_labels=("x", "v"), ctrl_labels=("force",),
        step_fn=toy_dynamics, goal_values=(0.0, 0.0), weight_values=(1.0, 0.1),
        ctrl_penalty=1e-2, bounds_in_dist_values=(-1.0, 1.0), bounds_ood_values=(-0.3, 0.3),
        sampler=sample_toy_states, feedback_law=toy_feedback, expert_tol=1e-6,
        expert_max_iter=50,
    )


    class ToyEnv(BoxConstrainedEnv):
        system = SYSTEM

        def _draw(self, surface, pygame):
            pygame.draw.circle(surface, (0, 0, 0), (250 + int(100 * self._x[0]), 250), 10)


    class ToyVectorEnv(BoxConstrainedVectorEnv):
        system = SYSTEM
''')


@pytest.fixture
def toy_env(tmp_path, monkeypatch):
    (tmp_path / "toy_env_module.py").write_text(TOY_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(envs.ENV_MODULES, "KCPO/Toy-v0",
                        ("toy_env_module", "ToyEnv", "ToyVectorEnv"))  # the one line
    envs.register_envs()
    yield "KCPO/Toy-v0"
    gym.registry.pop("KCPO/Toy-v0", None)
    sys.modules.pop("toy_env_module", None)


def test_fifth_env_plugs_in_everywhere(toy_env, tmp_path, monkeypatch):
    from kcpo_gym.experts import BoxDDPExpert
    from kcpo_gym.policies import FeedbackController

    assert toy_env in envs.env_ids()
    toy = envs.system("toy")
    assert toy.env_id == toy_env and envs.canonical_env_id("toy") == toy_env
    env = gym.make(toy_env, u_bounds=(-0.5, 0.5))
    obs, _ = env.reset(seed=0)
    obs, r, *_ = env.step(FeedbackController("toy").act(obs))
    assert r < 0
    vec = gym.make_vec(toy_env, num_envs=3, vectorization_mode="vector_entry_point")
    vobs, _ = vec.reset(seed=0)
    assert vobs["state"].shape == (3, 2)
    expert = BoxDDPExpert("toy", horizon=8)
    assert (expert.tol, expert.max_iter) == (1e-6, 50)  # the settings live on the system
    x0 = toy.sample_initial_states(6, 0)
    sol = expert.plan(x0, *toy.bounds_ood)
    assert bool(sol.converged.all()) and bool((sol.u.abs() <= 0.3).all())

    from kcpo_gym.data import open_dataset
    from kcpo_gym.experts.generation import generate_dataset

    path = generate_dataset("toy/boxddp-T8-v0", tmp_path / "toy.h5",
                            counts={"train": 10, "val": 4, "test": 4}, progress=False)
    with open_dataset(path) as ds:
        assert ds.env_id == toy_env and ds.horizon == 8
        assert ds["train"]["u"].shape == (10, 8, 1)
        assert ds["test_ood"]["converged"].all()
        np.testing.assert_array_equal(ds["test_ood"]["x_init"], ds["test"]["x_init"])
