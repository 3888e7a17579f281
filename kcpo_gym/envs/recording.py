"""Run one episode of an env under a policy, and save its frames (GIF, MP4 or PNG frames)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kcpo_gym.core.files import atomic_path

FRAME_FORMATS = (".gif", ".mp4", ".png")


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


def run_episode(env: gym.Env, policy: Any, seed: int, options: dict | None = None,
                record: bool = False, on_step: Callable[[], None] | None = None,
                steps: int | None = None) -> Episode:
    """One episode from ``reset(seed=seed, options=options)`` to termination or truncation, by
    the one closed-loop runner (:func:`kcpo_gym.envs.rollout.run_closed_loop`, on a one-env
    ``SyncVectorEnv`` around ``env``, which stays open).

    ``policy`` is a :class:`kcpo_gym.policies.BasePolicy` (anything with ``act(obs)`` taking a
    batch of one observation; its ``reset()`` is called first, e.g. to drop a receding-horizon
    warm start). ``steps`` caps the episode (default the env's time limit). A diverged episode
    (non-finite state) ends there with return ``-inf``. ``on_step`` is called after every
    step."""
    from kcpo_gym.envs.rollout import run_closed_loop

    start = time.perf_counter()
    if steps is None:
        steps = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    if steps is None:
        steps = env.unwrapped.system.max_episode_steps  # type: ignore[attr-defined]
    frames: list[np.ndarray] = []

    def after(t: int) -> None:
        if record:
            frames.append(env.render())
        if t and on_step is not None:
            on_step()

    vec = gym.vector.SyncVectorEnv([lambda: env])
    r = run_closed_loop(vec, policy, steps, seed=seed, options=options, on_step=after)
    return Episode(env.spec.id if env.spec else type(env).__name__,
                   getattr(policy, "name", type(policy).__name__), seed,
                   -float(r.total_cost[0]), int((r.violation[0] > 0).sum()), int(r.steps[0]),
                   bool(r.diverged[0]), time.perf_counter() - start, frames)


def save_frames(frames: list[np.ndarray], out: str | os.PathLike, fps: int = 20) -> Path:
    """Write frames ``[H, W, 3]`` uint8 to ``out``: a ``.gif``, an ``.mp4`` (needs the ``video``
    extra: ``pip install 'kcpo-gym[video]'``), or a ``.png`` name, which becomes
    ``<stem>_000.png``, ``<stem>_001.png``, ... beside it. Every file is written atomically.
    Returns the path written (the first frame for PNG)."""
    from PIL import Image

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in FRAME_FORMATS:
        raise ValueError(f"out must end in one of {', '.join(FRAME_FORMATS)}, got {str(out)!r}")
    if not frames:
        raise ValueError("no frames to save")
    if suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the encoder; imageio finds it)
        except ModuleNotFoundError:
            raise ValueError("writing MP4 needs the video extra: pip install "
                             "'kcpo-gym[video]' (or write .gif / .png frames)") from None
        with atomic_path(out, suffix=".mp4") as tmp:
            with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264",
                                    macro_block_size=1, ffmpeg_log_level="error") as writer:
                for f in frames:
                    writer.append_data(f)
        return out
    images = [Image.fromarray(f) for f in frames]
    if suffix == ".gif":
        with atomic_path(out) as tmp:
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=int(1000 / fps), loop=0)
        return out
    for i, img in enumerate(images):
        with atomic_path(out.with_name(f"{out.stem}_{i:03d}.png")) as tmp:
            img.save(tmp, format="PNG")
    return out.with_name(f"{out.stem}_000.png")
