"""Run one episode of an env under a policy and save its frames (GIF, or a folder of PNGs)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

Policy = Callable[[Any], np.ndarray]
FRAME_FORMATS = (".gif", ".png")


@dataclass
class Episode:
    """Summary of one closed-loop episode."""

    env_id: str
    policy: str
    seed: int
    episode_return: float
    violating_steps: int
    steps: int
    diverged: bool
    wall_time_s: float
    frames: list[np.ndarray] = field(default_factory=list, repr=False)


def random_policy(env: gym.Env, seed: int) -> Policy:
    """Uniform controls inside each episode's box, read from the observation. -> u [m]."""
    rng = np.random.default_rng(seed)
    base = env.unwrapped

    def act(obs: Any) -> np.ndarray:
        lo, hi = base.episode_bounds
        return rng.uniform(lo, hi).astype(np.float32)

    return act


def run_episode(env: gym.Env, policy: Policy, seed: int, policy_name: str = "policy",
                options: dict | None = None, record: bool = False,
                on_step: Callable[[], None] | None = None) -> Episode:
    """One episode from ``reset(seed=seed, options=options)`` to termination or truncation.

    ``policy(obs) -> action``; a policy with a ``reset()`` method is reset first (e.g. to drop a
    receding-horizon warm start)."""
    start = time.perf_counter()
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    obs, _ = env.reset(seed=seed, options=options)
    frames = [env.render()] if record else []
    total, steps, diverged, info = 0.0, 0, False, {"violating_steps": 0}
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        total += float(reward)
        steps += 1
        if record:
            frames.append(env.render())
        if on_step is not None:
            on_step()
        if terminated or truncated:
            diverged = bool(info.get("diverged", False))
            break
    return Episode(env.spec.id if env.spec else type(env).__name__, policy_name, seed, total,
                   int(info["violating_steps"]), steps, diverged,
                   time.perf_counter() - start, frames)


def save_frames(frames: list[np.ndarray], out: str | os.PathLike, fps: int = 20) -> Path:
    """Write frames [H, W, 3] uint8 to ``out``: a ``.gif``, or a ``.png`` name, which becomes
    ``<stem>_000.png``, ``<stem>_001.png``, ... beside it. The GIF is written to a temporary name
    and renamed, so an interrupted write never leaves a broken file. Returns the path written."""
    from PIL import Image

    out = Path(out)
    if out.suffix.lower() not in FRAME_FORMATS:
        raise ValueError(f"out must end in one of {FRAME_FORMATS}, got {str(out)!r}")
    if not frames:
        raise ValueError("no frames to save")
    out.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    if out.suffix.lower() == ".gif":
        tmp = out.with_name(out.name + ".tmp")
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(1000 / fps), loop=0)
        os.replace(tmp, out)
        return out
    for i, img in enumerate(images):
        frame = out.with_name(f"{out.stem}_{i:03d}.png")
        tmp = frame.with_name(frame.name + ".tmp")
        img.save(tmp, format="PNG")
        os.replace(tmp, frame)
    return out.with_name(f"{out.stem}_000.png")
