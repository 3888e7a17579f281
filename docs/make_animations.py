"""Render the animation at the top of each env page (``docs/envs/*.md``), as Gymnasium's pages
open with one: each env under its feedback controller (the ``controller`` policy of
``kcpo-gym rollout``), seed 0, the in-dist box, its first steps, downscaled and written as a
small looping GIF to ``docs/_static/envs/<short name>.gif`` (committed; the docs build and the
tests never regenerate them).

    SDL_VIDEODRIVER=dummy MUJOCO_GL=egl python docs/make_animations.py [--envs ID ...]

The analytic envs draw with pygame (headless with ``SDL_VIDEODRIVER=dummy``, set here when
unset). ``KCPO/ReacherMujoco-v0`` uses MuJoCo's own renderer, which needs an OpenGL library
(``MUJOCO_GL=egl``, the default set here, or ``osmesa``); where none loads, that env is skipped
with its reason and the command exits 1 after writing the others. The engine variants need
their extras (``pip install -e '.[mujoco,pymunk]'``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")  # read when mujoco is imported: before kcpo_gym's

OUT = Path(__file__).resolve().parent / "_static" / "envs"
#: Per env: (steps rendered, every how many steps a frame is kept), so that the controller has
#: reached the goal by the end. At dt = 0.05 s and 10 frames a second a stride of 2 is real
#: time (the reachers, stride 3, play 1.5x faster; the differential drive, dt = 0.25 s, 5x).
ENVS = {
    "KCPO/Pendulum-v0": (60, 2),
    "KCPO/CartpoleSwingUp-v0": (80, 2),
    "KCPO/CartpoleSwingUpPymunk-v0": (80, 2),
    "KCPO/Reacher-v0": (100, 3),
    "KCPO/ReacherMujoco-v0": (100, 3),
    "KCPO/DifferentialDrive-v0": (60, 2),
    "KCPO/DifferentialDrive-v1": (60, 2),
}
WIDTH = 200  # pixels (the envs render 500 x 500)
FPS = 10


def render(env_id: str, out_dir: Path = OUT, width: int = WIDTH, fps: int = FPS) -> Path:
    """One episode of ``env_id`` under its feedback controller (seed 0), its frames
    ``[width, width, 3]`` written to ``out_dir/<short name>.gif``; returns the path.
    ``RuntimeError`` where the env cannot render here (MuJoCo without OpenGL)."""
    import gymnasium as gym
    import numpy as np
    from PIL import Image

    import kcpo_gym  # noqa: F401  (registers the envs)
    from kcpo_gym.envs import system
    from kcpo_gym.envs.recording import run_episode, save_frames
    from kcpo_gym.policies import resolve

    steps, stride = ENVS[env_id]
    spec = system(env_id)
    kwargs = {"render_backend": "mujoco"} if env_id == "KCPO/ReacherMujoco-v0" else {}
    env = gym.make(env_id, render_mode="rgb_array", max_episode_steps=steps, **kwargs)
    try:
        episode = run_episode(env, resolve("controller", env_id, seed=0), seed=0, record=True,
                              steps=steps)
    finally:
        env.close()
    frames = [np.asarray(Image.fromarray(f).resize((width, width), Image.LANCZOS))
              for f in episode.frames[::stride]]
    out_dir.mkdir(parents=True, exist_ok=True)
    return save_frames(frames, out_dir / f"{spec.short_name}.gif", fps=fps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS),
                        metavar="ID", help="the envs to render (default: every env page's)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"folder (default {OUT})")
    args = parser.parse_args(argv)
    skipped = []
    for env_id in args.envs:
        try:
            path = render(env_id, args.out)
        except RuntimeError as err:  # MuJoCo's renderer without an OpenGL library
            skipped.append(env_id)
            print(f"{env_id}: skipped ({' '.join(str(err).split())})", file=sys.stderr)
            continue
        print(f"{env_id}: {path} ({path.stat().st_size / 1024:.0f} KB)")
    return 1 if skipped else 0


if __name__ == "__main__":
    sys.exit(main())
