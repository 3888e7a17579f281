"""The ``kcpo-gym`` command. User errors print one line to stderr and exit with code 2
(:mod:`kcpo_gym.core.cli`)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from kcpo_gym.core.cli import UserError, run


def _cmd_envs(args: argparse.Namespace) -> int:
    from kcpo_gym.envs import env_ids, system

    ids = env_ids()
    w = max(len(e) for e in ids)
    head = f"{'id':{w}s} {'n':>2s} {'m':>2s} {'dt':>5s} {'steps':>5s} {'in-dist box':>16s} " \
           f"{'OOD box':>16s}  state / control"
    print(head)
    print("-" * len(head))
    for env_id in ids:
        s = system(env_id)
        ind = "({:g}, {:g})".format(*s.bounds_in_dist_values)
        ood = "({:g}, {:g})".format(*s.bounds_ood_values)
        print(f"{env_id:{w}s} {s.n_state:2d} {s.n_ctrl:2d} {s.dt:5.2f} {s.max_episode_steps:5d} "
              f"{ind:>16s} {ood:>16s}  ({', '.join(s.state_labels)}) / "
              f"({', '.join(s.ctrl_labels)})")
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    import gymnasium as gym
    from tqdm import tqdm

    from kcpo_gym.envs import system
    from kcpo_gym.envs.recording import FRAME_FORMATS, run_episode, save_frames
    from kcpo_gym.policies import resolve

    env_system = system(args.env_id)
    if os.path.splitext(args.out)[1].lower() not in FRAME_FORMATS:
        raise UserError(f"--out must end in one of {', '.join(FRAME_FORMATS)}, got {args.out!r}")
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be >= 1, got {args.steps}")
    from kcpo_gym.core.cli import check_out_path

    check_out_path("--out", args.out)  # before any env, policy or episode
    env = gym.make(env_system.env_id, render_mode="rgb_array",
                   **({"max_episode_steps": args.steps} if args.steps else {}))
    options = {"u_bounds": tuple(args.u_bounds)} if args.u_bounds else None
    policy = resolve(args.policy, env_system.env_id, seed=args.seed)
    steps = args.steps or env_system.max_episode_steps
    with tqdm(total=steps, desc=f"{env_system.short_name} {args.policy}", unit="step") as bar:
        ep = run_episode(env, policy, args.seed, options, record=True, on_step=bar.update,
                         steps=steps)  # the one closed-loop runner (envs.rollout)
    path = save_frames(ep.frames, args.out, fps=env.metadata["render_fps"])
    env.close()
    print(f"{env_system.env_id} {args.policy}: return {ep.episode_return:.3f}, "
          f"{ep.violating_steps} violating steps, {ep.steps} steps"
          f"{' (diverged)' if ep.diverged else ''} -> {path}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    import time

    from kcpo_gym.demo import format_comparison, format_table, published_board, run_demo, zoo_board

    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.preset not in ("smoke", "quick", "paper", "none"):
        raise UserError(f"--leaderboard must be smoke, quick, paper or none, got {args.preset!r}")
    from kcpo_gym.core.files import probe_writable

    probe_writable(args.out, is_dir=True)
    if hasattr(sys.stdout, "reconfigure"):  # each table on screen as soon as it is made
        sys.stdout.reconfigure(line_buffering=True)
    published = published_board(args.baseline)  # a bad --baseline fails before any work
    start = time.perf_counter()
    print("kcpo-gym demo: the env tour, the shipped zoo scored on every track, and the zoo "
          "beside the published board\n")
    _cmd_envs(args)
    rows = run_demo(args.out, episodes=args.episodes, seed=args.seed)
    print("\n1. Env tour: closed-loop episodes (mean return) under the in-dist and the OOD box")
    print(format_table(rows))
    print(f"   GIFs of the feedback controller: {args.out}/<env>-controller.gif")
    print("\n2. The shipped zoo (seed 0, 250 epochs each) on every track, no training")
    board = zoo_board(args.out, workers=args.workers, progress=True)
    print(f"   board files, figures and leaderboard.html: {args.out}/")
    print(f"   the full table: kcpo-gym leaderboard show {args.out}")
    if published is None:
        print("\n3. (no published board here: run from a checkout, or pass --baseline DIR)")
    else:
        print(f"\n3. The zoo beside the published board {published[1]}")
        print(format_comparison(board.board, published[0]))
    if args.preset != "none":
        from kcpo_gym import leaderboard

        out = os.path.join(args.out, "leaderboard")
        print(f"\n4. The {args.preset} leaderboard (trains every policy on every analytic env)")
        trained = leaderboard.run(preset=args.preset, executor="process", out_dir=out,
                                  progress=True)
        print(trained.markdown)
    print(f"\ndemo done in {time.perf_counter() - start:.0f} s. To train and score every policy: "
          "kcpo-gym leaderboard run --preset quick")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error convention: one line on stderr, exit code 2 (the
    usage is one ``--help`` away); subcommand parsers inherit it."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from kcpo_gym import __version__

    parser = _Parser(
        prog="kcpo-gym", description="Constrained-control environments, solvers and datasets.")
    parser.add_argument("--version", action="version", version=f"kcpo-gym {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("envs", help="list the environments")
    p.set_defaults(func=_cmd_envs)

    p = sub.add_parser("rollout", help="render one episode of any policy to a GIF, MP4 or PNGs")
    p.add_argument("env_id", help="env id, e.g. KCPO/Pendulum-v0 (or its short name)")
    p.add_argument("--out", required=True,
                   help="output FILE.gif, FILE.mp4 (the video extra) or FILE.png (PNG frames)")
    p.add_argument("--policy", default="controller",
                   help="controller (the env's feedback controller, default), random (uniform in "
                        "the box), expert (Box-DDP, T=10, closed loop), a zoo name (kcpo, rnn, "
                        "reflexnet, riccatinet: the pretrained policy), a zoo id "
                        "(kcpo/pendulum-T10-v0) or a checkpoint file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="episode length (default: the env's)")
    p.add_argument("--u-bounds", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="the episode's control box (default: the in-dist box)")
    p.set_defaults(func=_cmd_rollout)

    p = sub.add_parser("demo", help="the main job on embedded defaults: env tour, the zoo on "
                                    "every track, beside the published board (no training)")
    p.add_argument("--out", default="results/demo", help="output folder (default results/demo)")
    p.add_argument("--leaderboard", dest="preset", default="none",
                   help="also train a leaderboard preset: quick, smoke, paper, or none "
                        "(default)")
    p.add_argument("--baseline", default=None, metavar="DIR",
                   help="the published board to compare with (default leaderboards/paper-T10)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all "
                                                             "cores)")
    p.add_argument("--episodes", type=int, default=2, help="tour episodes per env, policy, box")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    _add_optional_subcommands(sub)
    return parser


def _add_optional_subcommands(sub) -> None:
    """Capabilities that bring their own subcommands (``<capability>/cli.py``)."""
    import importlib

    for module in ("kcpo_gym.data.cli", "kcpo_gym.policies.cli", "kcpo_gym.leaderboard.cli"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            continue
        mod.add_subparsers(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
