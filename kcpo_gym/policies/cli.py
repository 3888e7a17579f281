"""``kcpo-gym train`` and ``kcpo-gym zoo {list,build,stage,pin}`` (``evaluate``: leaderboard).

Errors follow :mod:`kcpo_gym.core.cli`: bad input (unknown policy or env, bad value, an output
path that cannot be written, a corrupt, edited or foreign checkpoint — a
:class:`~kcpo_gym.policies.checkpoint.CheckpointError`, a ``ValueError``) prints one line and
exits 2. Output paths are probed (:func:`kcpo_gym.core.cli.check_out_path`) before any training.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from kcpo_gym.core.cli import UserError, check_out_path
from kcpo_gym.data.registry import DATA_FAMILIES

__all__ = ["add_subparsers"]


def _positive(flag: str, value: int, minimum: int = 1) -> int:
    if value < minimum:
        raise UserError(f"{flag} must be >= {minimum}, got {value}")
    return value


# -- train --------------------------------------------------------------------------------------
def _cmd_train(args: argparse.Namespace) -> int:
    from kcpo_gym.data.registry import family_dataset_id
    from kcpo_gym.envs import canonical_env_id, system
    from kcpo_gym.policies.registry import list_policies, make
    from kcpo_gym.policies.training import fit

    known = list_policies(variants=True)  # the rows that read the box train too
    if args.policy not in known:
        raise UserError(f"unknown policy {args.policy!r}; known: {', '.join(known)}")
    env_id = canonical_env_id(args.env)
    short = system(env_id).short_name
    epochs = _positive("--epochs", args.epochs)  # 0 would write an untrained checkpoint
    horizon = _positive("--horizon", args.horizon)
    seed = _positive("--seed", args.seed, 0)
    if args.dataset is not None and args.data is not None:
        raise UserError("give --dataset or --data, not both")
    dataset = args.dataset or family_dataset_id(env_id, horizon, args.data or "boxddp")
    out = Path(args.out or f"results/checkpoints/{args.policy}_{short}-T{horizon}-seed{seed}"
                           ".safetensors")
    check_out_path("--out", out)
    policy = make(args.policy, env_id, horizon=horizon, seed=seed)
    history = fit(policy, dataset, epochs=epochs, seed=seed, progress=not args.quiet)
    path = policy.save(out)
    if history:
        last = history[-1]
        seconds = sum(h["seconds"] for h in history)
        print(f"{args.policy} on {env_id} (T={horizon}, seed {seed}, {dataset}): {epochs} epochs "
              f"in {seconds:.1f} s; train loss {last['train_loss']:.4g}, val MSE "
              f"{last['val_mse']:.4g}, val_ood MSE {last['val_ood_mse']:.4g}")
    print(f"checkpoint -> {path}")
    return 0


# -- zoo ----------------------------------------------------------------------------------------
def _cmd_zoo_list(args: argparse.Namespace) -> int:
    from kcpo_gym.policies.zoo import cache_dir, read_manifest, shipped_dir

    entries = read_manifest()
    if not entries:
        print("the zoo manifest lists no policies")
        return 0
    print(f"{'id':34s} {'KiB':>6s} {'dtype':>7s} {'mse test':>10s} {'mse ood':>10s}  where")
    for key, e in sorted(entries.items()):
        where = [name for name, folder in (("cache", cache_dir()), ("shipped", shipped_dir()))
                 if (folder / e["file"]).is_file()]
        m = e.get("metrics", {})
        print(f"{key:34s} {e['size'] / 1024:6.0f} {e.get('weights_dtype', '?'):>7s} "
              f"{m.get('mse_test', float('nan')):10.4g} {m.get('mse_test_ood', float('nan')):10.4g}"
              f"  {', '.join(where) or 'remote'}")
    return 0


def _cmd_zoo_build(args: argparse.Namespace) -> int:
    from kcpo_gym.policies.zoo import build, default_ids, parse_zoo_id

    if args.all == bool(args.ids):
        raise UserError("give zoo ids (e.g. kcpo/pendulum-T10-v0) or --all, not both or neither")
    ids = default_ids() if args.all else args.ids
    for i in ids:
        parse_zoo_id(i)
    epochs = _positive("--epochs", args.epochs)  # 0 would publish untrained checkpoints
    if args.publish is not None:
        check_out_path("--publish", args.publish, is_dir=True)
    built = build(ids, epochs=epochs, publish=args.publish, progress=not args.quiet)
    for key, e in built.items():
        m = e["metrics"]
        print(f"{key}: mse test {m['mse_test']:.4g}, test_ood {m['mse_test_ood']:.4g}, "
              f"{e['weights_dtype']}, {e['size'] / 1024:.0f} KiB, sha256 {e['sha256'][:12]}")
    where = args.publish if args.publish is not None else "the local cache"
    print(f"{len(built)} checkpoint(s) -> {where}")
    return 0


def _cmd_zoo_stage(args: argparse.Namespace) -> int:
    from kcpo_gym.policies.zoo import stage

    out = check_out_path("DIR", args.out, is_dir=True)
    board = args.board
    if board is None:  # the published paper board, shipped with the package
        from kcpo_gym.core.published import board_dir

        board = board_dir("paper-T10") / "leaderboard.json"
    written = stage(out, args.ids or None, board=board)
    print(f"{len(written)} file(s) -> {out}; upload with `huggingface-cli upload "
          f"<org>/<repo> {out}`, then run `kcpo-gym zoo pin <commit>`")
    return 0


def _cmd_zoo_pin(args: argparse.Namespace) -> int:
    from kcpo_gym.data.hub import check_commit
    from kcpo_gym.policies.zoo import pin

    try:
        check_commit(args.commit, "COMMIT")
    except ValueError as exc:
        raise UserError(str(exc)) from None
    repo, pinned = pin(args.commit, args.repo, args.manifest, check=not args.no_check)
    print(f"pinned {len(pinned)} checkpoint(s) of {repo} to {args.commit}")
    return 0


def add_subparsers(subparsers: argparse._SubParsersAction) -> None:
    """Register ``train`` and ``zoo {list,build}`` on the ``kcpo-gym`` command."""
    p = subparsers.add_parser("train", help="train a policy on its expert dataset (a checkpoint)",
                              description="Train POLICY on ENV's expert dataset by imitation and "
                                          "write one checkpoint file.")
    p.add_argument("policy", metavar="POLICY", help="kcpo, rnn, reflexnet, riccatinet or a plug-in")
    p.add_argument("env", metavar="ENV", help="env id or short name (e.g. pendulum)")
    p.add_argument("--epochs", type=int, default=250, help="training epochs (default 250)")
    p.add_argument("--seed", type=int, default=0, help="initialisation and shuffling seed")
    p.add_argument("--horizon", type=int, default=10, help="planning horizon T (default 10)")
    p.add_argument("--dataset", default=None,
                   help="dataset id (default <env>/boxddp-T<horizon>-v0)")
    p.add_argument("--data", choices=DATA_FAMILIES, default=None,
                   help="train on the data family's dataset for ENV: boxddp (default) or mpc "
                        "(<env>/mpc-H<H>-T<horizon>-v0)")
    p.add_argument("--out", default=None, help="checkpoint file (default results/checkpoints/"
                                               "<policy>_<env>-T<T>-seed<K>.safetensors)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    zoo = subparsers.add_parser("zoo", help="pretrained policies: list, build",
                                description="The pretrained policies (zoo/manifest.json).")
    sub = zoo.add_subparsers(dest="zoo_command", metavar="COMMAND", required=True)
    p = sub.add_parser("list", help="the zoo's policies and where they are")
    p.set_defaults(func=_cmd_zoo_list)
    p = sub.add_parser("build", help="train zoo policies by the default protocol",
                       description="Train zoo ids (seed 0, the env's boxddp dataset) into the "
                                   "local cache, or into --publish DIR with its manifest.")
    p.add_argument("ids", nargs="*", metavar="ID", help="zoo ids, e.g. kcpo/pendulum-T10-v0")
    p.add_argument("--all", action="store_true", help="every built-in policy on every env, T=10")
    p.add_argument("--publish", default=None, metavar="DIR",
                   help="write checkpoints and manifest entries to DIR (e.g. zoo)")
    p.add_argument("--epochs", type=int, default=250, help="training epochs (default 250)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_zoo_build)
    p = sub.add_parser("stage", help="write the Hugging Face Hub repo folder (checkpoints + "
                                     "model cards)")
    p.add_argument("out", metavar="DIR", help="the folder for `huggingface-cli upload`")
    p.add_argument("--ids", nargs="+", default=None, metavar="ID", help="zoo ids (default all)")
    p.add_argument("--board", default=None, metavar="JSON",
                   help="the leaderboard.json whose rows the cards quote (default the published "
                        "paper-T10 board)")
    p.set_defaults(func=_cmd_zoo_stage)
    p = sub.add_parser("pin", help="record the Hub commit of an upload in the zoo manifest")
    p.add_argument("commit", metavar="COMMIT", help="the 40-hex commit of the upload")
    p.add_argument("--repo", default=None, help="the Hub repo (default the one the manifest names)")
    p.add_argument("--manifest", default=None, help="the zoo manifest (default the package's)")
    p.add_argument("--no-check", action="store_true",
                   help="do not check the files at COMMIT through the Hub's revision API")
    p.set_defaults(func=_cmd_zoo_pin)
