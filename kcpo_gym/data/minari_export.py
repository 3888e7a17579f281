"""Export closed-loop episodes of a dataset's expert as a Minari dataset.

Each episode starts from a dataset sample: ``reset(options={"state": x_init, "u_bounds": (lo, hi),
"goal": goal})`` (the per-episode bounds travel through the reset options, so the recorded
observations carry them), and the given policy acts in closed loop until the episode ends. The
caller supplies the policy (any object with ``act(obs)``, ``reset()``, ``name`` and ``env_id``, the
:class:`kcpo_gym.policies.BasePolicy` protocol); ``kcpo-gym datasets export-minari`` passes the
dataset's own expert (:func:`kcpo_gym.data.registry.expert_policy`: for Box-DDP datasets the
receding-horizon ``ExpertPolicy`` with the dataset's horizon, tolerance and iteration cap).
``minari.load_dataset(minari_id)`` opens the result; its ``env_spec`` re-creates the env.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from kcpo_gym.data.dataset import Dataset

__all__ = ["default_minari_id", "export_minari"]


def _record_episode(env: gym.Env, policy: Any, episode_id: int, seed: int, options: dict) -> Any:
    """One closed-loop episode as a Minari ``EpisodeBuffer`` (T+1 observations, T steps)."""
    from minari.data_collector import EpisodeBuffer

    obs, _ = env.reset(seed=seed, options=options)
    policy.reset()
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    done = False
    while not done:
        action = policy.act(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        done = terminated or truncated
    stacked = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return EpisodeBuffer(id=episode_id, seed=seed, observations=stacked,
                         actions=np.stack(actions), rewards=rewards, terminations=terms,
                         truncations=truncs, infos={})


def default_minari_id(dataset_id: str) -> str:
    """``"pendulum/boxddp-T10-v0"`` -> ``"kcpo-gym/pendulum-boxddp-T10-v0"``."""
    env, name = dataset_id.split("/", 1)
    return f"kcpo-gym/{env}-{name}"


def export_minari(ds: Dataset, policy: Any, minari_id: str | None = None,
                  splits: Sequence[str] = ("test", "test_ood"), episodes: int | None = 10,
                  max_episode_steps: int | None = None, overwrite: bool = False,
                  progress: bool = True, algorithm_name: str | None = None) -> Any:
    """Record ``episodes`` closed-loop episodes of ``policy`` per split; returns the
    MinariDataset.

    Args:
        ds: the dataset whose initial states, goals and per-sample bounds start the episodes.
        policy: the acting policy (``act(obs)``, ``reset()``, ``name``, ``env_id``) for
            ``ds.env_id``, e.g. ``kcpo_gym.policies.ExpertPolicy(env_id, horizon, tol=...,
            max_iter=...)`` built from ``ds.metadata["expert"]["parameters"]``.
        minari_id: default ``kcpo-gym/<env>-<name>`` (:func:`default_minari_id`).
        episodes: per split (None: every sample of the split).
        algorithm_name: recorded in the Minari metadata (default from ``policy.name``).

    Raises ``ValueError`` if ``minari_id`` exists and ``overwrite`` is false, for an unknown split,
    or for a policy of another env; ``TypeError`` for an object without ``act``/``reset``.
    """
    import minari

    if not (callable(getattr(policy, "act", None)) and callable(getattr(policy, "reset", None))):
        raise TypeError(f"policy must have act(obs) and reset(), got {type(policy).__name__}")
    if getattr(policy, "env_id", ds.env_id) != ds.env_id:
        raise ValueError(f"policy acts in {policy.env_id!r}, the dataset is of {ds.env_id!r}")
    minari_id = minari_id or default_minari_id(ds.dataset_id)
    for split in splits:
        if split not in ds:
            raise ValueError(f"split {split!r} is not in {ds.path} (has {', '.join(ds.splits)})")
    if minari_id in minari.list_local_datasets():
        if not overwrite:
            raise ValueError(f"Minari dataset {minari_id!r} exists; pass overwrite to replace it")
        minari.delete_dataset(minari_id)
    if algorithm_name is None:
        horizon = getattr(policy, "horizon", None)
        algorithm_name = f"{getattr(policy, 'name', type(policy).__name__)} (closed loop" + \
            (f", receding horizon T={horizon})" if horizon else ")")
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(ds.env_id, **kwargs)
    plan = [(split, i) for split in splits
            for i in range(ds.counts[split] if episodes is None else min(episodes,
                                                                         ds.counts[split]))]
    buffers = []
    for k, (split, i) in enumerate(tqdm(plan, desc=f"minari {minari_id}", unit="ep",
                                        disable=not progress)):
        s = ds[split]
        options = {"state": s["x_init"][i], "u_bounds": (s["u_lower"][i], s["u_upper"][i])}
        if "goal" in s:
            options["goal"] = s["goal"][i]
        buffers.append(_record_episode(env, policy, k, int(i), options))
    # Minari's DataCollector needs jax to append steps; whole episodes go in directly.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*author_email.*")  # no contact address to give
        dataset = minari.create_dataset_from_buffers(
            dataset_id=minari_id,
            buffer=buffers,
            env=env.spec,
            eval_env=env.spec,
            algorithm_name=algorithm_name,
            author="kcpo-gym",
            code_permalink="https://pypi.org/project/kcpo-gym/",
            description=(f"Closed-loop {algorithm_name} episodes from the initial states and "
                         f"per-episode control bounds of {ds.dataset_id} (splits: "
                         f"{', '.join(splits)}); bounds passed through reset options and "
                         "observed as u_lower/u_upper."),
        )
    env.close()
    return dataset
