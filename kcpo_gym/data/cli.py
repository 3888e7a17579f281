"""``kcpo-gym datasets ...``: list, download, verify, generate and export expert datasets.

The top-level ``kcpo-gym`` parser calls :func:`add_subparsers` with its subparsers action and runs
``args.func`` through :func:`kcpo_gym.core.cli.run`, the one error convention: exit 0 on success,
1 for a failed check or transfer (bad checksum, bad format, network: the data errors are registered
with :func:`kcpo_gym.core.cli.add_check_errors` when this module is imported), 2 for a user error
(unknown id, missing file, no remote configured, no generator installed); errors are one line on
stderr, never a traceback.

Adding a command takes a few lines: write ``configure(parser)`` (adds its arguments) and
``run(args) -> int`` (import heavy modules inside ``run``; raise
:class:`~kcpo_gym.core.cli.UserError` or ``ValueError`` for bad input), then either add a
:class:`Command` to :data:`COMMANDS` here or call :func:`register_command` before
:func:`add_subparsers` runs.

The commands that run an expert (``generate``, ``verify``'s regeneration, ``export-minari``) get it
from the registry's entry points (:mod:`kcpo_gym.data.registry`), never by importing the packages
that provide it. ``python -m kcpo_gym.data.cli datasets list`` runs these commands without the
top-level CLI.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from kcpo_gym.core.cli import (
    EXIT_FAILED,
    EXIT_OK,
    UserError,
    add_check_errors,
    check_out_path,
    run,
)

from .errors import (
    ChecksumError,
    DatasetFormatError,
    DownloadError,
    GeneratorUnavailableError,
    ManifestError,
)

__all__ = [
    "Command",
    "COMMANDS",
    "register_command",
    "add_subparsers",
    "build_parser",
    "main",
    "run_list",
    "run_download",
    "run_verify",
    "run_generate",
    "run_export_minari",
    "run_stage",
    "run_pin",
]

add_check_errors(ChecksumError, DatasetFormatError, ManifestError, DownloadError)

RunFn = Callable[[argparse.Namespace], "int | None"]


@dataclass(frozen=True)
class Command:
    """One ``kcpo-gym datasets <name>`` subcommand."""

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: RunFn


def _progress(args: argparse.Namespace) -> bool | None:
    """``--no-progress`` -> False; otherwise None (a bar on a terminal)."""
    return False if getattr(args, "no_progress", False) else None


def _human_size(n: int | None) -> str:
    if n is None:
        return "-"
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"  # pragma: no cover


# --------------------------------------------------------------------------------------------------
# datasets list


def _configure_list(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the manifest entries as JSON")


def _availability(dataset_id: str) -> str:
    from .registry import check_copy, get_entry, local_copies

    entry = get_entry(dataset_id)
    for source, path in local_copies(dataset_id):
        checked = entry if source != "generated" else None
        if path.is_file() and check_copy(path, dataset_id, checked) is None:
            return {"cache": "cached", "shipped": "shipped", "generated": "generated"}[source]
    return "remote" if entry.published else "not published"


def run_list(args: argparse.Namespace) -> int:
    """Print the datasets of the manifest (id, env, horizon, split sizes, file size, where it
    is)."""
    from .registry import get_manifest

    manifest = get_manifest()
    if args.json:
        print(json.dumps(manifest.to_json()["datasets"], indent=2))
        return EXIT_OK
    if not manifest.entries:
        where = manifest.path or "no manifest found"
        print(f"no datasets in the manifest ({where})")
        return EXIT_OK
    rows = [("ID", "ENV", "T", "SPLITS", "SIZE", "AVAILABLE")]
    for dataset_id in manifest.ids():
        e = manifest.entries[dataset_id]
        splits = " ".join(f"{k}={v}" for k, v in e.splits.items())
        rows.append(
            (
                dataset_id,
                e.env_id,
                str(e.horizon),
                splits,
                _human_size(e.size),
                _availability(dataset_id),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    return EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets download


def _configure_download(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "ids", nargs="+", metavar="ID", help="dataset id(s), see `kcpo-gym datasets list`"
    )
    p.add_argument(
        "--remote",
        default=None,
        help="hf://<org>/<repo>@<commit> (the Hugging Face Hub, pinned to a commit), or a base "
             "URL (http://, https://, file://); default $KCPO_GYM_REMOTE, then the manifest's "
             "pinned Hub commit",
    )
    p.add_argument(
        "--force", action="store_true", help="download again even if a verified copy is cached"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run_download(args: argparse.Namespace) -> int:
    """Download dataset(s) into the cache, verified by sha256; print each path."""
    from .registry import download, get_entry

    for dataset_id in args.ids:
        get_entry(dataset_id)  # unknown ids fail before any transfer
    for dataset_id in args.ids:
        path = download(
            dataset_id,
            remote=args.remote,
            force=args.force,
            progress=_progress(args),
        )
        print(path)
    return EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets verify


def _configure_verify(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "target", metavar="ID-or-PATH", help="a dataset id (checks its local copies) or a file"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--regenerate",
        dest="regenerate",
        action="store_true",
        help="also regenerate from the file's recorded recipe and compare (bit for bit where "
        "the bytes are the same; minutes for an mpc set; fails when no generator is available)",
    )
    g.add_argument(
        "--no-regenerate",
        dest="regenerate",
        action="store_false",
        help="do not regenerate (the default)",
    )
    p.set_defaults(regenerate=False)
    p.add_argument("--json", action="store_true", help="print the reports as JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the regeneration's progress")


def run_verify(args: argparse.Namespace) -> int:
    """Verify a dataset file or the local copies of an id, one line per check: format, sha256,
    labels (re-certified at their stored plans under the recorded certificate), replay (every
    stored step through the env's dynamics) and, with ``--regenerate``, regeneration from the
    recorded recipe (see :mod:`kcpo_gym.data.verify`). Exit 1 when a check fails."""
    from .registry import dataset_file, get_generator, local_copies
    from .verify import verify_file

    target = args.target
    is_path = os.path.exists(target) or target.endswith((".h5", ".hdf5"))
    files: list[tuple[str, Path, bool]] = []  # (label, path, check sha256)
    if is_path:
        path = Path(target)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        files.append((str(path), path, True))
    else:
        dataset_file(target)  # unknown ids fail here
        for source, path in local_copies(target):
            if path.is_file():
                files.append((f"{source} {path}", path, source != "generated"))
        if not files:
            raise FileNotFoundError(
                f"no local copy of {target!r} to verify; download it first "
                f"(kcpo-gym datasets download {target}) or generate it "
                f"(kcpo-gym datasets generate {target})"
            )
    failed = False
    regenerated = False
    reports = []
    for label, path, checksum in files:
        # one regeneration per command: of the first copy that opens
        regenerate = args.regenerate and not regenerated
        if regenerate:
            from .dataset import open_dataset

            try:
                with open_dataset(path) as ds:
                    get_generator(ds.dataset_id)
            except GeneratorUnavailableError as exc:
                raise UserError(str(exc)) from None
            except (OSError, DatasetFormatError):
                regenerate = False  # the format check reports it
        report = verify_file(path, checksum=checksum, regenerate=regenerate,
                             progress=_progress(args))
        regenerated |= regenerate
        reports.append(report)
        if not args.json:
            for check in report.results:
                print(f"{label}: {check.line()}")
        failed |= not report.ok
    if args.json:
        print(json.dumps([r.to_dict() for r in reports], indent=1))
    else:
        print("verify: FAILED" if failed else "verify: OK")
    return EXIT_FAILED if failed else EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets generate


def _configure_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("ids", nargs="*", metavar="ID",
                   help="dataset id(s), e.g. pendulum/boxddp-T10-v0 (any horizon: -T<T>-; "
                        "another seed: -T<T>-seed<k>-v0)")
    p.add_argument("--all", action="store_true",
                   help="every default id (each env at T=10 and T=20, seed 0)")
    p.add_argument("--publish", metavar="DIR", default=None,
                   help="write into DIR and add/refresh the entries of DIR/manifest.json "
                        "(maintainers: DIR=datasets); default: the cache's generated/ folder")
    p.add_argument("--seed", type=int, default=None,
                   help="protocol seed k: generates the seed-k id of each ID "
                        "(<env>/boxddp-T<T>-seed<k>-v0; k=0 is the plain id)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _with_seed(dataset_id: str, seed: int | None) -> str:
    """``dataset_id`` with its seed set to ``seed`` (``None``: as given); checks the id."""
    from kcpo_gym.envs import canonical_env_id

    from .schema import format_dataset_id, parse_dataset_id

    name = parse_dataset_id(dataset_id)
    canonical_env_id(name.env)  # unknown envs fail before any work
    if seed is None:
        return dataset_id
    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")
    if name.seed not in (0, seed):
        raise UserError(f"{dataset_id!r} names seed {name.seed}, but --seed is {seed}")
    return format_dataset_id(name.env, name.horizon, seed, expert=name.expert,
                             version=name.version, plan_horizon=name.plan_horizon,
                             variant=name.variant)


def _publish(out_dir: Path, path: Path, dataset_id: str, summary: dict) -> None:
    """Add or refresh the entry of ``path`` in ``out_dir/manifest.json`` (locked read-modify-
    write, atomic)."""
    from kcpo_gym.core.files import file_lock

    from .manifest import (
        MANIFEST_FORMAT,
        MANIFEST_VERSION,
        load_manifest,
        make_entry,
        write_manifest,
    )

    manifest_file = out_dir / "manifest.json"
    key, entry = make_entry(path, stats=summary, description=f"Box-DDP expert plans, {dataset_id}")
    with file_lock(manifest_file):
        data = (load_manifest(manifest_file).to_json() if manifest_file.exists() else
                {"format": MANIFEST_FORMAT, "manifest_version": MANIFEST_VERSION, "datasets": {}})
        hub = data["datasets"].get(key, {}).get("hub")
        if hub is not None:  # the same place on the Hub; pinned again only if the bytes are
            same = data["datasets"][key].get("sha256") == entry["sha256"]
            entry["hub"] = hub if same else {**hub, "commit": None}
        data["datasets"][key] = entry
        write_manifest(manifest_file, data)


def run_generate(args: argparse.Namespace) -> int:
    """Run each id's generator (the Box-DDP expert by the default protocol) and write the
    dataset(s); resumable. Prints path, size, time and the smallest converged fraction."""
    from .dataset import open_dataset
    from .registry import default_dataset_ids, generate, generated_dir
    from .schema import dataset_file_name

    ids = list(args.ids) + (default_dataset_ids() if args.all else [])
    if not ids:
        raise UserError("name at least one dataset id, or --all")
    ids = list(dict.fromkeys(_with_seed(i, args.seed) for i in ids))  # bad ids fail first
    out_dir = Path(args.publish) if args.publish else generated_dir()
    if args.publish:
        check_out_path("--publish", out_dir, is_dir=True)
    for dataset_id in ids:
        start = time.perf_counter()
        try:
            path = generate(dataset_id, out_dir / dataset_file_name(dataset_id),
                            progress=_progress(args))
        except GeneratorUnavailableError as exc:
            raise UserError(str(exc)) from None
        took = time.perf_counter() - start
        with open_dataset(path) as ds:
            summary = ds.summary()
        conv = min(s["converged_fraction"] for s in summary.values())
        print(f"{dataset_id}: {path} ({path.stat().st_size / 1024:.0f} KiB, {took:.1f} s, "
              f"min converged fraction {conv:.3f})")
        if args.publish:
            _publish(out_dir, path, dataset_id, summary)
    return EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets export-minari


def _configure_export_minari(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", metavar="ID-or-PATH", help="a dataset id or a dataset file")
    p.add_argument("--minari-id", default=None,
                   help="Minari dataset id (default kcpo-gym/<env>-<name>, "
                        "e.g. kcpo-gym/pendulum-boxddp-T10-v0)")
    p.add_argument("--splits", nargs="+", default=["test", "test_ood"],
                   help="splits whose initial states and bounds start the episodes")
    p.add_argument("--episodes", type=int, default=10, help="episodes per split (default 10)")
    p.add_argument("--steps", type=int, default=None, help="episode length (default the env's)")
    p.add_argument("--force", action="store_true", help="replace an existing Minari dataset")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run_export_minari(args: argparse.Namespace) -> int:
    """Closed-loop episodes of the dataset's own expert (with its horizon, tolerance and
    iteration cap) as a Minari dataset (``minari.load_dataset`` opens it)."""
    try:
        import minari  # noqa: F401
    except ModuleNotFoundError:
        raise UserError("Minari is not installed: pip install 'kcpo-gym[minari]'") from None
    from .dataset import open_dataset
    from .minari_export import export_minari
    from .registry import expert_policy, load

    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        raise UserError("--episodes and --steps must be >= 1")
    ds = open_dataset(args.target) if os.path.exists(args.target) else load(args.target)
    with ds:
        try:
            policy = expert_policy(ds)
        except GeneratorUnavailableError as exc:
            raise UserError(str(exc)) from None
        out = export_minari(ds, policy, args.minari_id, splits=args.splits,
                            episodes=args.episodes, max_episode_steps=args.steps,
                            overwrite=args.force, progress=not args.no_progress)
    print(f"{out.spec.dataset_id}: {out.total_episodes} episodes, {out.total_steps} steps "
          f"(minari.load_dataset({out.spec.dataset_id!r}))")
    return EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets stage / pin


def _configure_stage(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="DIR", help="the Hub repo folder to write (for "
                                              "`huggingface-cli upload <repo> DIR --repo-type "
                                              "dataset`)")
    p.add_argument("--ids", nargs="+", metavar="ID", default=None,
                   help="published ids to stage (default: every published id)")
    p.add_argument("--remote", default=None,
                   help="where to get files that are not here (as for download)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def run_stage(args: argparse.Namespace) -> int:
    """Write the Hub dataset repo folder: the published files at their manifest paths (their
    bytes checked against the manifest's sha256) and the dataset card ``README.md``."""
    from .hub import stage_datasets
    from .registry import get_entry, get_manifest, hub_location, load

    manifest = get_manifest()
    ids = args.ids or [i for i in manifest.ids() if manifest.entries[i].published]
    entries = {i: get_entry(i) for i in ids}  # unknown ids fail before any work
    unpublished = [i for i, e in entries.items() if not e.published]
    if unpublished:
        raise UserError(f"not published (no sha256 in the manifest): {', '.join(unpublished)}")
    out = Path(args.out)
    check_out_path("DIR", out, is_dir=True)
    files = []
    for dataset_id, entry in entries.items():
        with load(dataset_id, remote=args.remote, progress=_progress(args)) as ds:
            files.append((dataset_id, entry, Path(ds.path), hub_location(dataset_id, entry)))
    written = stage_datasets(out, files)
    print(f"{len(files)} dataset(s) and README.md -> {out} ({len(written)} files); upload with "
          f"`huggingface-cli upload {files[0][3].repo} {out} --repo-type dataset`, then run "
          "`kcpo-gym datasets pin <commit>`")
    return EXIT_OK


def _configure_pin(p: argparse.ArgumentParser) -> None:
    p.add_argument("commit", metavar="COMMIT", help="the 40-hex commit of the upload")
    p.add_argument("--repo", default=None, help="the Hub repo (default: the one the manifest "
                                                "names)")
    p.add_argument("--manifest", default=None,
                   help="the manifest to edit (default the package's datasets/manifest.json)")
    p.add_argument("--no-check", action="store_true",
                   help="do not check the files at COMMIT through the Hub's revision API")


def run_pin(args: argparse.Namespace) -> int:
    """Write COMMIT into the ``hub`` block of every manifest entry of the repo, after checking
    (unless ``--no-check``) that the repo at COMMIT holds each file with its sha256."""
    from kcpo_gym.core.files import file_lock

    from .hub import check_commit, check_pinned_files, pin_entries
    from .manifest import load_manifest, write_manifest
    from .registry import manifest_path

    try:
        check_commit(args.commit, "COMMIT")
    except ValueError as exc:
        raise UserError(str(exc)) from None
    path = Path(args.manifest) if args.manifest else manifest_path()
    if path is None or not path.is_file():
        raise UserError(f"no manifest to pin ({path or 'the package has none'})")
    with file_lock(path):
        data = load_manifest(path).to_json()
        entries, repo, pinned = pin_entries(data["datasets"], args.commit, args.repo)
        if not args.no_check:
            check_pinned_files(repo, args.commit, {
                entries[i]["hub"]["path"]: (entries[i]["sha256"], entries[i]["size"])
                for i in pinned}, repo_type="dataset")
        write_manifest(path, {**data, "datasets": entries})
    print(f"pinned {len(pinned)} dataset(s) of {repo} to {args.commit} in {path}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------------
# registration


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command(
            "list", "list the published datasets and where they are", _configure_list, run_list
        ),
        Command(
            "download",
            "download datasets into the cache, verified by sha256",
            _configure_download,
            run_download,
        ),
        Command(
            "verify",
            "check what a dataset file claims: format, sha256, its labels' certificate, "
            "its steps' replay (--regenerate: bit for bit)",
            _configure_verify,
            run_verify,
        ),
        Command("generate", "run the Box-DDP expert and write dataset(s) (resumable)",
                _configure_generate, run_generate),
        Command("export-minari", "export closed-loop expert episodes as a Minari dataset",
                _configure_export_minari, run_export_minari),
        Command("stage", "write the Hugging Face Hub repo folder (files + dataset card)",
                _configure_stage, run_stage),
        Command("pin", "record the Hub commit of an upload in the manifest",
                _configure_pin, run_pin),
    )
}


def register_command(
    name: str,
    help: str,
    configure: Callable[[argparse.ArgumentParser], None],
    run: RunFn,
) -> None:
    """Add (or replace) a ``datasets`` subcommand; call before :func:`add_subparsers`."""
    COMMANDS[name] = Command(name, help, configure, run)


def add_subparsers(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datasets {list,download,verify,...}`` on the top-level CLI's subparsers action.

    Each leaf parser gets ``func=<run function>``; dispatch with ``args.func(args)``.
    """
    parser = subparsers.add_parser(
        "datasets",
        help="expert datasets: list, download, verify, generate, export",
        description="Expert datasets: list, download (verified by sha256), verify, generate, "
                    "export to Minari.",
    )
    sub = parser.add_subparsers(dest="datasets_command", metavar="COMMAND")
    sub.required = True
    for cmd in COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(func=cmd.run)
    return parser


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone ``kcpo-gym`` parser holding only the ``datasets`` commands."""
    parser = argparse.ArgumentParser(prog="kcpo-gym")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    add_subparsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (e.g. ``["datasets", "list"]``) and run the command with
    :func:`kcpo_gym.core.cli.run`; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
