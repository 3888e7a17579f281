"""``fit``: imitation training of a learned policy on an expert dataset, top to bottom.

AdamW on the policy's own :meth:`~kcpo_gym.policies.Policy.loss` over shuffled minibatches of the
``train`` split (the boxes stored per sample, the in-distribution ones in the published
datasets); after every epoch the imitation MSE on ``val`` and ``val_ood``. No model selection:
the policy keeps its final weights. The test splits are never read.

Determinism: the shuffling generator and the torch generator (inside a forked RNG state, so the
caller's is untouched) are seeded with ``seed``; with :func:`~kcpo_gym.policies.make`'s seed, the
same seeds give the same weights on the same CPU build and thread count.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from kcpo_gym.core.validation import check_int
from kcpo_gym.data.imitation import imitation_mse, plan_split
from kcpo_gym.policies.base import Policy

__all__ = ["FIELDS", "fit", "resolve_dataset", "split_tensors"]

#: The split fields a policy's loss reads.
FIELDS = ("x_init", "u_lower", "u_upper", "goal", "x", "u")


def resolve_dataset(dataset: Any) -> Any:
    """A dataset id (``"pendulum/boxddp-T10-v0"``, via :func:`kcpo_gym.data.load`) or an
    already loaded dataset (returned as it is)."""
    if isinstance(dataset, str):
        from kcpo_gym.data import load

        return load(dataset)
    if not isinstance(dataset, Mapping):
        raise TypeError(f"dataset must be a dataset id or a loaded dataset, "
                        f"got {type(dataset).__name__}")
    return dataset


def split_tensors(split: Mapping[str, Any], dtype: torch.dtype = torch.float32,
                  ) -> dict[str, torch.Tensor]:
    """The fields of :data:`FIELDS` present in a split as torch tensors of ``dtype``."""
    return {k: torch.as_tensor(np.array(split[k], dtype=np.float64)).to(dtype)
            for k in FIELDS if k in split}


def _check_compatible(policy: Policy, dataset: Any) -> None:
    meta = getattr(dataset, "metadata", {})
    env_id, horizon = meta.get("env_id"), meta.get("horizon")
    if env_id is not None and env_id != policy.env_id:
        raise ValueError(f"dataset: {dataset_id(dataset)} is for {env_id}, the policy acts in "
                         f"{policy.env_id}")
    if horizon is not None and int(horizon) != policy.horizon:
        raise ValueError(f"dataset: {dataset_id(dataset)} has horizon {horizon}, the policy "
                         f"plans {policy.horizon} steps")
    for split in ("train", "val", "val_ood"):
        if split not in dataset:
            raise ValueError(f"dataset: {dataset_id(dataset)} has no {split!r} split")


def dataset_id(dataset: Any) -> str | None:
    """The id of a loaded dataset (its ``dataset_id`` metadata), if it has one."""
    return getattr(dataset, "metadata", {}).get("dataset_id")


def fit(policy: Policy, dataset: Any, epochs: int = 250, batch_size: int = 100,
        lr: float = 1e-3, weight_decay: float = 1e-2, seed: int = 0,
        progress: bool = True, train_episodes: int | None = None) -> list[dict[str, float]]:
    """Train ``policy`` in place by imitation on ``dataset``'s ``train`` split.

    Args:
        policy: a :class:`~kcpo_gym.policies.Policy` (e.g. from
            :func:`~kcpo_gym.policies.make`).
        dataset: a dataset id or a loaded dataset (:func:`kcpo_gym.data.load`) of the policy's
            env and horizon.
        epochs, batch_size, lr, weight_decay: AdamW training (defaults: the paper's).
        seed: seeds the shuffling (and anything random in the policy's loss).
        progress: show a progress bar.
        train_episodes: the data budget K: train on the samples of the first K episodes of a
            receding-horizon dataset's train split (its ``episode`` field; ``ValueError`` for a
            dataset without episodes, or K beyond them); None: the whole split.

    Returns:
        One dict per epoch: ``epoch`` (1-based), ``train_loss`` (mean loss over the epoch's
        batches, weighted by size), ``val_mse``, ``val_ood_mse`` (imitation MSE after the epoch),
        ``seconds`` (wall time of the epoch, validation included). ``policy.dataset_id`` is set.
    """
    from tqdm.auto import tqdm

    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be a kcpo_gym.policies.Policy, got {type(policy).__name__}")
    epochs = check_int("epochs", epochs, minimum=0)
    batch_size = check_int("batch_size", batch_size, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    if not (lr > 0 and weight_decay >= 0):
        raise ValueError(f"lr must be > 0 and weight_decay >= 0, got {lr}, {weight_decay}")

    # 1. data: train for the updates, val and val_ood for the curves (never the test splits)
    dataset = resolve_dataset(dataset)
    _check_compatible(policy, dataset)
    train = split_tensors(dataset["train"], policy.dtype)
    if train_episodes is not None:
        keep = _first_episodes(dataset["train"], check_int("train_episodes", train_episodes,
                                                           minimum=1))
        train = {k: v[keep] for k, v in train.items()}
    val, val_ood = dataset["val"], dataset["val_ood"]
    n_train = train["x_init"].shape[0]

    # 2. optimiser and seeding
    # the fused kernel (on the CPU since torch 2.4, hence setup.cfg's torch>=2.4): the same
    # update, a third of the time of the per-tensor loop
    fused = all(q.device.type == "cpu" for q in policy.parameters())
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=weight_decay,
                                  fused=fused or None)
    shuffle = torch.Generator().manual_seed(seed)
    run_name = f"{policy.name} {policy.system.short_name} T{policy.horizon} seed{seed}"
    history: list[dict[str, float]] = []

    # 3. epochs of shuffled minibatches, then the validation curves
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        bar = tqdm(range(1, epochs + 1), desc=run_name, disable=not progress, leave=False)
        for epoch in bar:
            start = time.perf_counter()
            policy.train()
            order = torch.randperm(n_train, generator=shuffle)
            total = 0.0
            for first in range(0, n_train, batch_size):
                rows = order[first:first + batch_size]
                batch = {k: v[rows] for k, v in train.items()}
                loss = policy.loss(batch)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"{run_name}: the loss became {loss.item()} at "
                                             f"epoch {epoch}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += loss.item() * rows.numel()
            policy.eval()
            record = {"epoch": epoch, "train_loss": total / n_train,
                      "val_mse": _split_mse(policy, val),
                      "val_ood_mse": _split_mse(policy, val_ood),
                      "seconds": time.perf_counter() - start}
            history.append(record)
            bar.set_postfix(loss=f"{record['train_loss']:.3g}", val=f"{record['val_mse']:.3g}",
                            ood=f"{record['val_ood_mse']:.3g}")
        bar.close()
    policy.dataset_id = dataset_id(dataset)
    return history


def _first_episodes(split: Mapping[str, Any], count: int) -> torch.Tensor:
    """The rows ``[N_K]`` of a receding-horizon split that belong to its first ``count``
    episodes (``episode < count``)."""
    if "episode" not in split:
        raise ValueError("train_episodes: the dataset has no episodes (only a receding-horizon "
                         "(mpc) dataset has)")
    episode = np.asarray(split["episode"])
    available = int(episode.max()) + 1
    if count > available:
        raise ValueError(f"train_episodes: {count} asked, the train split has {available}")
    return torch.from_numpy(np.flatnonzero(episode < count))


def _split_mse(policy: Policy, split: Mapping[str, Any]) -> float:
    return imitation_mse(plan_split(policy, split), split["u"])
