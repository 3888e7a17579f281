"""Export closed-loop expert episodes of a dataset as a Minari dataset.

Each episode starts from a dataset sample: ``reset(options={"state": x_init, "u_bounds": (lo, hi),
"goal": goal})`` (the per-episode bounds travel through the reset options, so the recorded
observations carry them), and the Box-DDP expert with the dataset's parameters acts in closed loop
(receding horizon, warm-started) until the episode ends. ``minari.load_dataset(minari_id)`` opens
the result; its ``env_spec`` re-creates the env.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from tqdm import tqdm

from kcpo_gym.data.dataset import Dataset


def _record_episode(env: gym.Env, expert: Any, episode_id: int, seed: int, options: dict) -> Any:
    """One closed-loop expert episode as a Minari ``EpisodeBuffer`` (T+1 observations, T steps)."""
    import numpy as np
    from minari.data_collector import EpisodeBuffer

    obs, _ = env.reset(seed=seed, options=options)
    expert.reset()
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    done = False
    while not done:
        action = expert.act(obs)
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


def export_minari(ds: Dataset, minari_id: str | None = None,
                  splits: Sequence[str] = ("test", "test_ood"), episodes: int | None = 10,
                  max_episode_steps: int | None = None, overwrite: bool = False,
                  progress: bool = True) -> Any:
    """Record ``episodes`` closed-loop expert episodes per split; returns the MinariDataset.

    episodes: per split (None: every sample of the split). Raises ``ValueError`` if
    ``minari_id`` exists and ``overwrite`` is false, or for an unknown split.
    """
    import minari

    from kcpo_gym.experts import BoxDDPExpert

    minari_id = minari_id or default_minari_id(ds.dataset_id)
    for split in splits:
        if split not in ds:
            raise ValueError(f"split {split!r} is not in {ds.path} (has {', '.join(ds.splits)})")
    if minari_id in minari.list_local_datasets():
        if not overwrite:
            raise ValueError(f"Minari dataset {minari_id!r} exists; pass overwrite to replace it")
        minari.delete_dataset(minari_id)
    params = dict(ds.metadata["expert"]["parameters"])
    expert = BoxDDPExpert(ds.env_id, horizon=ds.horizon, tol=params.get("tol"),
                          max_iter=params.get("max_iter"))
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
        buffers.append(_record_episode(env, expert, k, int(i), options))
    # Minari's DataCollector needs jax to append steps; whole episodes go in directly.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*author_email.*")  # no contact address to give
        dataset = minari.create_dataset_from_buffers(
            dataset_id=minari_id,
            buffer=buffers,
            env=env.spec,
            eval_env=env.spec,
            algorithm_name=f"{expert.name} (receding horizon, T={expert.horizon})",
            author="kcpo-gym",
            code_permalink="https://pypi.org/project/kcpo-gym/",
            description=(f"Closed-loop {expert.name} episodes from the initial states and "
                         f"per-episode control bounds of {ds.dataset_id} (splits: "
                         f"{', '.join(splits)}); bounds passed through reset options and "
                         "observed as u_lower/u_upper."),
        )
    env.close()
    return dataset
