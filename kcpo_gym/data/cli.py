"""``kcpo-gym datasets ...``: list, download and verify expert datasets.

The top-level ``kcpo-gym`` parser calls :func:`add_subparsers` with its subparsers action and then
dispatches with ``return args.func(args)``; each command's ``run_*`` function returns the exit code:
0 success, 1 a failed check or transfer (bad checksum, bad format, network), 2 a user error (unknown
id, missing file, no remote configured). Errors are one line on stderr, never a traceback.

Adding a command (e.g. ``datasets generate`` or ``export-minari``) takes a few lines: write
``configure(parser)`` (adds its arguments) and ``run(args) -> int`` (import heavy modules inside
``run``; decorate it with :func:`command` for the error handling), then either add a
:class:`Command` to :data:`COMMANDS` here or call :func:`register_command` before
:func:`add_subparsers` runs::

    @command
    def run_generate(args): ...
        return 0
    register_command("generate", "run the expert, write a dataset", configure_gen, run_generate)

``python -m kcpo_gym.data.cli datasets list`` runs these commands without the top-level CLI.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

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
    "command",
    "register_command",
    "add_subparsers",
    "build_parser",
    "main",
    "run_list",
    "run_download",
    "run_verify",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

RunFn = Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class Command:
    """One ``kcpo-gym datasets <name>`` subcommand."""

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: RunFn


def _error(args: argparse.Namespace, exc: BaseException) -> None:
    name = getattr(args, "datasets_command", None) or "datasets"
    msg = " ".join(str(exc).split()) or type(exc).__name__
    print(f"kcpo-gym datasets {name}: error: {msg}", file=sys.stderr)


def command(fn: RunFn) -> RunFn:
    """Wrap a ``run(args) -> int`` with the exit-code convention and one-line error messages."""

    @functools.wraps(fn)
    def run(args: argparse.Namespace) -> int:
        try:
            return int(fn(args))
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except (ChecksumError, DatasetFormatError, ManifestError, DownloadError) as exc:
            _error(args, exc)
            return EXIT_FAILED
        except (ValueError, FileNotFoundError, GeneratorUnavailableError) as exc:
            _error(args, exc)
            return EXIT_USAGE

    return run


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
        if path.is_file() and check_copy(path, entry, checksum=source != "generated") is None:
            return {"cache": "cached", "shipped": "shipped", "generated": "generated"}[source]
    return "remote" if entry.published else "not published"


@command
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
        help="base URL (http://, https://, file://); default $KCPO_GYM_REMOTE",
    )
    p.add_argument(
        "--force", action="store_true", help="download again even if a verified copy is cached"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


@command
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
            progress=False if args.no_progress else None,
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
        action="store_const",
        const="always",
        help="regenerate and compare (fails when no generator is available)",
    )
    g.add_argument(
        "--no-regenerate",
        dest="regenerate",
        action="store_const",
        const="never",
        help="only check format and sha256",
    )
    p.set_defaults(regenerate="auto")


def _print_report(label: str, report: object) -> None:
    for line in getattr(report, "checks", []):
        print(f"{label}: {line}")
    for line in getattr(report, "problems", []):
        print(f"{label}: FAILED {line}")


@command
def run_verify(args: argparse.Namespace) -> int:
    """Verify a dataset file or the local copies of an id: format, sha256, and (when a generator is
    available, or with ``--regenerate``) regeneration within the tolerances of
    :mod:`kcpo_gym.data.verify`."""
    from .registry import get_entry, get_generator, local_copies
    from .verify import regenerate_and_compare, verify_file

    target = args.target
    is_path = os.path.exists(target) or target.endswith((".h5", ".hdf5"))
    files: list[tuple[str, Path, bool]] = []  # (label, path, check sha256)
    if is_path:
        path = Path(target)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        files.append((str(path), path, True))
    else:
        get_entry(target)
        for source, path in local_copies(target):
            if path.is_file():
                files.append((f"{source} {path}", path, source != "generated"))
        if not files:
            raise FileNotFoundError(
                f"no local copy of {target!r} to verify; download it first "
                f"(kcpo-gym datasets download {target})"
            )
    failed = False
    first_good: Path | None = None
    for label, path, checksum in files:
        report = verify_file(path, checksum=checksum)
        _print_report(label, report)
        failed |= not report.ok
        if report.ok and first_good is None:
            first_good = path
    if args.regenerate != "never" and first_good is not None:
        try:
            get_generator()
        except GeneratorUnavailableError as exc:
            if args.regenerate == "always":
                raise
            print(f"regenerate: skipped ({exc})")
        else:
            cmp = regenerate_and_compare(first_good)
            worst = max(cmp.max_abs_diff.values(), default=0.0)
            if cmp.ok:
                print(
                    f"regenerate: OK ({first_good}; max |diff| {worst:.3g}; "
                    f"{cmp.iterations_differ} iteration count(s) differ)"
                )
            for line in cmp.problems:
                print(f"regenerate: FAILED {line}")
            failed |= not cmp.ok
    print("verify: FAILED" if failed else "verify: OK")
    return EXIT_FAILED if failed else EXIT_OK


# --------------------------------------------------------------------------------------------------
# datasets generate


def _configure_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("ids", nargs="*", metavar="ID",
                   help="dataset id(s), e.g. pendulum/boxddp-T10-v0 (other horizons: -T20-)")
    p.add_argument("--all", action="store_true",
                   help="every default id (the four envs at T=10 and T=20)")
    p.add_argument("--publish", metavar="DIR", default=None,
                   help="write into DIR and add/refresh the entries of DIR/manifest.json "
                        "(maintainers: DIR=datasets); default: the cache's generated/ folder")
    p.add_argument("--seed", type=int, default=0, help="protocol seed (default 0)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


@command
def run_generate(args: argparse.Namespace) -> int:
    """Run the Box-DDP expert by the SPEC protocol and write the dataset(s); resumable."""
    import time

    from kcpo_gym.experts.generation import (
        default_dataset_ids,
        generate_dataset,
        parse_dataset_id,
    )

    from .dataset import open_dataset
    from .manifest import default_file_name, load_manifest, make_entry, write_manifest
    from .registry import generated_dir

    ids = list(args.ids) + (default_dataset_ids() if args.all else [])
    if not ids:
        raise ValueError("name at least one dataset id, or --all")
    for dataset_id in ids:
        parse_dataset_id(dataset_id)  # bad ids fail before any work
    out_dir = Path(args.publish) if args.publish else generated_dir()
    for dataset_id in dict.fromkeys(ids):
        start = time.perf_counter()
        path = generate_dataset(dataset_id, out_dir / default_file_name(dataset_id),
                                seed=args.seed, progress=not args.no_progress)
        took = time.perf_counter() - start
        with open_dataset(path) as ds:
            summary = ds.summary()
        conv = min(s["converged_fraction"] for s in summary.values())
        print(f"{dataset_id}: {path} ({path.stat().st_size / 1024:.0f} KiB, {took:.1f} s, "
              f"min converged fraction {conv:.3f})")
        if args.publish:
            manifest_file = out_dir / "manifest.json"
            data = (load_manifest(manifest_file).to_json() if manifest_file.exists()
                    else {"format": "kcpo-gym-manifest", "manifest_version": 1, "datasets": {}})
            key, entry = make_entry(path, stats=summary,
                                    description=f"Box-DDP expert plans, {dataset_id}")
            data["datasets"][key] = entry
            write_manifest(manifest_file, data)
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


@command
def run_export_minari(args: argparse.Namespace) -> int:
    """Closed-loop expert episodes as a Minari dataset (``minari.load_dataset`` opens it)."""
    try:
        import minari  # noqa: F401
    except ModuleNotFoundError:
        raise ValueError("Minari is not installed: pip install 'kcpo-gym[minari]'") from None
    from .dataset import open_dataset
    from .minari_export import export_minari
    from .registry import load

    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        raise ValueError("--episodes and --steps must be >= 1")
    ds = (open_dataset(args.target) if os.path.exists(args.target) else load(args.target))
    with ds:
        out = export_minari(ds, args.minari_id, splits=args.splits, episodes=args.episodes,
                            max_episode_steps=args.steps, overwrite=args.force,
                            progress=not args.no_progress)
    print(f"{out.spec.dataset_id}: {out.total_episodes} episodes, {out.total_steps} steps "
          f"(minari.load_dataset({out.spec.dataset_id!r}))")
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
            "check a dataset's format and sha256 (and regenerate it when possible)",
            _configure_verify,
            run_verify,
        ),
        Command("generate", "run the Box-DDP expert and write dataset(s) (resumable)",
                _configure_generate, run_generate),
        Command("export-minari", "export closed-loop expert episodes as a Minari dataset",
                _configure_export_minari, run_export_minari),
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
        help="expert datasets: list, download, verify",
        description="Expert datasets: list, download (verified by sha256), verify.",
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
    """Parse ``argv`` (e.g. ``["datasets", "list"]``) and run the command; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
