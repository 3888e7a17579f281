"""``kcpo-gym leaderboard {run,show,references}`` and ``kcpo-gym evaluate``.

Bad input (an unknown env or policy, a negative seed, zero epochs, an unwritable ``--out``)
prints one line and exits 2 (:mod:`kcpo_gym.core.cli`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kcpo_gym.core.cli import EXIT_FAILED, UserError, check_out_path, out_file
from kcpo_gym.data.registry import DATA_FAMILIES

__all__ = ["add_subparsers"]


def _cmd_run(args: argparse.Namespace) -> int:
    from kcpo_gym.leaderboard.sweep import run, sweep_protocol

    if args.seeds is not None and any(s < 0 for s in args.seeds):
        raise UserError(f"--seeds must be non-negative, got {args.seeds}")
    if args.epochs is not None and args.epochs < 1:
        raise UserError(f"--epochs must be >= 1, got {args.epochs}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.episodes is not None and args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.batch_size is not None and args.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.address is not None and args.executor != "ray":
        raise UserError("--address is only for --executor ray")
    given = {"envs": args.envs, "seeds": args.seeds, "epochs": args.epochs,
             "horizon": args.horizon, "data": args.data, "episodes": args.episodes,
             "batch_size": args.batch_size, "families": args.families,
             "family_episodes": args.family_episodes, "family_seed": args.family_seed,
             "curve_scales": args.curve_scales, "control": args.control,
             "control_seeds": args.control_seeds}
    protocol = sweep_protocol(args.preset, args.baseline, **given)
    from kcpo_gym.leaderboard.presets import preset_policies

    try:
        board = run(protocol, args.policies or preset_policies(args.preset), args.out,
                    args.executor, args.workers, args.address, progress=not args.no_progress,
                    figures=not args.no_figures, html=not args.no_html, baseline=args.baseline,
                    run_missing=not args.no_run)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    print(board.markdown)
    print(f"results in {board.out_dir}/ (leaderboard.json, leaderboard.csv, leaderboard.md, "
          f"runs/, checkpoints/{'' if args.no_figures else ', figures/'}"
          f"{'' if args.no_html else ', leaderboard.html'})")
    if board.failed:
        print(f"kcpo-gym: {len(board.failed)} run(s) failed (their errors are in runs/): "
              f"{', '.join(board.failed)}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from kcpo_gym.leaderboard.board import show

    if args.out is not None and not args.html:
        raise UserError("--out is only for --html")
    # finishes or undoes an interrupted re-scoring first (the page too is then of one board),
    # and validates the board: one line and exit 2 if it is not one
    table = show(args.dir)
    if not args.html:
        print(table)
        return 0
    from kcpo_gym.leaderboard.html import HTML_NAME, write_html

    out = Path(args.dir) / HTML_NAME if args.out is None else out_file(args.out, HTML_NAME)
    _refuse_board_file(Path(args.dir), out)
    check_out_path("--out", out)
    print(write_html(args.dir, out=out))
    return 0


def _refuse_board_file(board_dir: Path, out: Path) -> None:
    """:class:`UserError` when the page ``out`` would overwrite a file of the board in
    ``board_dir``: anything inside its tree (``leaderboard.json``, ``runs/``,
    ``checkpoints/``, ``figures/``, ...) but its own page."""
    from kcpo_gym.leaderboard.html import HTML_NAME

    board, target = board_dir.resolve(), out.resolve()
    if target != board / HTML_NAME and target.is_relative_to(board):
        raise UserError(f"--out {out}: a file of the board {board_dir} (the page would "
                        f"overwrite it); name a path outside it, or {board_dir / HTML_NAME}")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    if not Path(args.checkpoint).is_file():
        raise UserError(f"{args.checkpoint}: no such checkpoint file")
    from kcpo_gym.leaderboard.evaluate import evaluate, json_safe

    result = evaluate(args.checkpoint, args.env, closed_loop=not args.no_closed_loop,
                      data=args.data)
    if args.json:
        print(json.dumps(json_safe(result), indent=2))
        return 0
    m = result["metrics"]
    print(f"{result['policy']} (trained on {result['trained_env_id']}, T={result['horizon']}, "
          f"{result['dataset_id']})")
    print(f"  imitation MSE   test {m['mse_test']:.4g}   test_ood {m['mse_test_ood']:.4g}")
    print(f"  max violation   {m['max_violation']:.3g}")
    if "closed_loop_max_violation" in m:
        for tag, box in (("test", "in-dist box"), ("ood", "OOD box")):
            cost, score = m[f"closed_loop_cost_{tag}"], m[f"closed_loop_score_{tag}"]
            print(f"  closed loop in {result['env_id']}, {box}: "
                  f"cost {'inf' if cost is None else f'{cost:.4g}'}, score "
                  f"{m.get(f'closed_loop_score_{tag}_reason') if score is None else f'{score:.1f}'}"
                  f", success {m[f'success_{tag}']:.2f}, "
                  f"{m[f'closed_loop_diverged_{tag}']} diverged")
        print(f"  max violation in closed loop {m['closed_loop_max_violation']:.3g}")
    return 0


def _cmd_rescore(args: argparse.Namespace) -> int:
    from kcpo_gym.leaderboard.rescore import rescore

    board = rescore(args.dir, platform_note=args.platform_note, figures=not args.no_figures)
    print(board.markdown)
    subs = "".join(f", {len(sub.runs)} in {where}/" for where, sub in board.sub_boards.items())
    print(f"re-scored {len(board.runs)} runs in {board.out_dir}/{subs} from their stored costs")
    return 0


def _cmd_time_expert(args: argparse.Namespace) -> int:
    from kcpo_gym.leaderboard.compute import time_experts
    from kcpo_gym.leaderboard.protocol import Protocol
    from kcpo_gym.leaderboard.schema import read_board
    from kcpo_gym.leaderboard.sweep import run

    board = read_board(args.dir)  # validates: one line and exit 2 if it is not a board
    path = time_experts(args.dir)
    for e in json.loads(path.read_text(encoding="utf-8"))["entries"]:
        print(f"{e['env_id']} ({e['dataset_id']}): the data's MPC, compiled: "
              f"{e['step_ms']:.3g} ms a step")
    protocol = board["protocol"]
    written = run(Protocol.from_record(protocol), protocol["policies"], args.dir,
                  progress=False, figures=not args.no_figures, run_missing=False)
    print(f"wrote {path} and the board in {written.out_dir}/ from its stored runs")
    return EXIT_FAILED if written.failed else 0


def _cmd_references(args: argparse.Namespace) -> int:
    from kcpo_gym.data.registry import family_dataset_id
    from kcpo_gym.envs import canonical_env_id
    from kcpo_gym.leaderboard.presets import default_envs
    from kcpo_gym.leaderboard.references import publish_references, references
    from kcpo_gym.leaderboard.tracks import TRACKS

    data = args.data or "boxddp"
    envs = [canonical_env_id(e) for e in (args.envs or default_envs(args.horizon, data))]
    targets: list[tuple[str, str | None]] = []
    twins = TRACKS["mismatch"].twins  # type: ignore[attr-defined]
    for env_id in envs:
        try:
            dataset_id = family_dataset_id(env_id, args.horizon, data)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        targets.append((dataset_id, None))
        if env_id in twins:
            targets.append((dataset_id, twins[env_id]))
    if args.publish:
        path = publish_references(targets, args.publish, progress=not args.no_progress,
                                  force=args.force)
        print(f"wrote {path}")
        return 0
    for dataset_id, env_id in targets:
        value = references(dataset_id, env_id, progress=not args.no_progress)
        for box, entry in value["boxes"].items():
            costs = ", ".join(f"{k} {v:.4g}" for k, v in entry["J"].items())
            print(f"{dataset_id}{'' if env_id is None else ' in ' + env_id} [{box}]: {costs}; "
                  f"100 mark: {entry['ref']}")
    return 0


def add_subparsers(subparsers: argparse._SubParsersAction) -> None:
    """Register ``leaderboard {run,show,references}`` and ``evaluate`` on the ``kcpo-gym``
    command."""
    p = subparsers.add_parser("evaluate", help="metrics of a checkpoint (imitation, closed loop)",
                              description="Imitation MSE on test and test_ood, the largest bound "
                                          "violation, and the closed-loop cost in the env from "
                                          "the test initial states with the in-dist and OOD "
                                          "boxes.")
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a checkpoint file")
    p.add_argument("--env", default=None, help="evaluate the closed loop in this env (same state "
                                               "and control dimensions; default the policy's)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--no-closed-loop", action="store_true", help="imitation metrics only")
    p.add_argument("--data", choices=DATA_FAMILIES, default=None,
                   help="score on this data family's dataset for the policy's env (default: "
                        "the dataset it was trained on)")
    p.set_defaults(func=_cmd_evaluate)

    from kcpo_gym.leaderboard.executors import EXECUTORS
    from kcpo_gym.leaderboard.presets import PRESETS

    lb = subparsers.add_parser("leaderboard", help="score every policy on every env: run, show",
                               description="The leaderboard: imitation (in-dist and OOD), the "
                                           "OOD curve and the closed loop, over seeds.")
    sub = lb.add_subparsers(dest="leaderboard_command", metavar="COMMAND", required=True)
    p = sub.add_parser("run", help="train and score a sweep (resumable)",
                       description="Train and score every (env, policy, seed) of a sweep, then "
                                   "write leaderboard.json/.csv/.md and figures. A killed sweep "
                                   "resumes: finished runs are not redone.")
    p.add_argument("--preset", choices=tuple(PRESETS), default=None,
                   help="smoke (1 seed, 2 epochs), quick (3 seeds, 30 epochs), paper (10 "
                        "seeds, 250 epochs; the default), mpc (the mpc data family, 5 seeds) or "
                        "mpc-dense (its every-step data, 10 seeds, the closed-loop OOD curve "
                        "and the data budget) or mpc-boxes (the box board: box-randomized data, "
                        "KCPO and the box-reading rows x 10 seeds, the blind baselines x 3 as a "
                        "control, every box family, 20 epochs = 1,600 updates at batch 250); "
                        "explicit options override it")
    p.add_argument("--envs", nargs="+", default=None, metavar="ENV",
                   help="env ids or short names (default: every env with a published dataset)")
    p.add_argument("--policies", nargs="+", default=None, metavar="POLICY",
                   help="registered policies (default: the preset's, else all, plug-ins "
                        "included; the rows that read the box by name: reflexnet+box, "
                        "rnn+box, riccatinet+box)")
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="K",
                   help="seeds (default: the preset's)")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default: the preset's)")
    p.add_argument("--horizon", type=int, default=None, help="horizon T (default 10)")
    p.add_argument("--executor", choices=EXECUTORS, default="process",
                   help="local, process (default: a worker pool) or ray")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes / local Ray CPUs (default: all cores)")
    p.add_argument("--address", default=None, help="a Ray cluster's address (--executor ray)")
    p.add_argument("--out", default="results/leaderboard", help="output directory")
    p.add_argument("--data", choices=DATA_FAMILIES, default=None,
                   help="the data family: boxddp (the paper's T-step plans; default), mpc "
                        "(the receding-horizon MPC's plans at the states it visits, every tenth "
                        "step) or mpc-dense (every step)")
    p.add_argument("--episodes", type=int, default=None, metavar="K",
                   help="the data budget: train on the first K train episodes of the mpc data "
                        "(part of the run identity; default all)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help="fit's minibatch size (part of the run identity; default the preset's, "
                        "else 100)")
    from kcpo_gym.envs.box_families import FAMILIES

    p.add_argument("--families", nargs="+", choices=tuple(FAMILIES), default=None,
                   metavar="FAMILY",
                   help="closed-loop box families to score (part of the run identity): "
                        f"{', '.join(FAMILIES)} (default: the preset's; mpc-boxes: all)")
    p.add_argument("--family-episodes", type=int, default=None, metavar="N",
                   help="episodes per box family from the test starts (default 40)")
    p.add_argument("--family-seed", type=int, default=None, metavar="K",
                   help="the seed the families' boxes are drawn from (default 0)")
    p.add_argument("--curve-scales", nargs="+", type=float, default=None, metavar="S",
                   help="the closed-loop OOD curve's symmetric box scales (default: the "
                        "preset's; mpc-boxes: 1.6 1.3 1.0 0.75 0.5 0.4 0.3 0.25)")
    p.add_argument("--control", nargs="+", default=None, metavar="POLICY",
                   help="control rows run beside the policies on --control-seeds (mpc-boxes: "
                        "the blind reflexnet, riccatinet, rnn)")
    p.add_argument("--control-seeds", nargs="+", type=int, default=None, metavar="K",
                   help="the control rows' seeds (default 0 1 2)")
    p.add_argument("--baseline", default=None, metavar="DIR",
                   help="a published board (e.g. leaderboards/paper-T10): its protocol and "
                        "runs are reused; only what it lacks (your policies) is run")
    p.add_argument("--no-run", action="store_true",
                   help="run nothing: write the boards of the runs already stored (a board "
                        "missing runs of the sweep is marked partial; run again to resume)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--no-html", action="store_true", help="skip leaderboard.html")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("show", help="print the markdown table of a finished sweep (--html: "
                                    "write its page)")
    p.add_argument("dir", metavar="DIR", help="the sweep's output directory")
    p.add_argument("--html", action="store_true",
                   help="write the board's self-contained HTML page (table, details, figures) "
                        "and print its path")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="where --html writes the page (default DIR/leaderboard.html; a "
                        "directory, or a path ending in /: leaderboard.html inside it; never "
                        "another file of the board)")
    p.set_defaults(func=_cmd_show)
    p = sub.add_parser("rescore", help="re-score a board from its stored costs (no retraining)",
                       description="Recompute every run's closed-loop scores from its stored "
                                   "costs under the current metric definitions, upgrade the run "
                                   "files to the current format, and rewrite the board, its "
                                   "figures and page (maintainers: after a definition change).")
    p.add_argument("dir", metavar="DIR", help="the board's directory")
    p.add_argument("--platform-note", default=None,
                   help="what is known of the machine, for runs that did not record it")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_cmd_rescore)
    p = sub.add_parser("time-expert", help="time the data's MPC on the compiled Box-DDP",
                       description="Time the data's MPC of every env of a board on the "
                                   "compiled Box-DDP, by the policies' step_ms protocol (batch "
                                   "1, one thread), write DIR/expert_timing.json with the "
                                   "platform, and rewrite the board from its stored runs (its "
                                   "experts' rows gain the compiled MPC's ms per step).")
    p.add_argument("dir", metavar="DIR", help="the board's directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_cmd_time_expert)
    p = sub.add_parser("references", help="the closed-loop reference costs (0 and 100 marks)",
                       description="Compute (or show the published) closed-loop references of "
                                   "each env's dataset; --publish writes DIR/references.json "
                                   "(maintainers: DIR=datasets).")
    p.add_argument("--envs", nargs="+", default=None, metavar="ENV")
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--data", choices=DATA_FAMILIES, default=None,
                   help="the data family's dataset of each env (default boxddp)")
    p.add_argument("--publish", metavar="DIR", default=None)
    p.add_argument("--force", action="store_true", help="recompute entries already published")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_references)
