"""The command-line error convention shared by every ``kcpo-gym`` subcommand.

Exit codes: :data:`EXIT_OK` (0) success, :data:`EXIT_FAILED` (1) a check or transfer that failed
(bad checksum, corrupt file, network), :data:`EXIT_USAGE` (2) bad input from the user (unknown
id, bad value, unwritable path, a file handed in that is corrupt, edited or foreign, such as a
policy checkpoint). Errors print one line on stderr, never a traceback.
A subcommand raises :class:`UserError` (or a ``ValueError``/``TypeError``/``FileNotFoundError``/
``PermissionError``) for bad input and :class:`CheckFailed` for a failed check; :func:`run`
turns them into the message and the exit code. :func:`check_out_path` is the one check of an
output flag (``--out``, ``--publish``) before any work; :func:`out_file` reads a trailing ``/``
as a directory. Warnings print one line each too.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "CheckFailed", "UserError", "check_out_path",
           "fail", "out_file", "run"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class UserError(Exception):
    """Bad input from the command line: one line on stderr, exit code 2."""


class CheckFailed(Exception):
    """A check, transfer or file that failed: one line on stderr, exit code 1."""


def check_out_path(flag: str, path: str | os.PathLike[str], *, is_dir: bool = False) -> Path:
    """``path`` given to ``flag``, probed by :func:`kcpo_gym.core.files.probe_writable` (its
    folder created, a file created and removed there); :class:`UserError` naming the flag and
    the path when it cannot be written."""
    from kcpo_gym.core.files import probe_writable

    try:
        return probe_writable(path, is_dir=is_dir)
    except (OSError, ValueError) as exc:
        raise UserError(f"{flag} {exc}") from None


def out_file(path: str | os.PathLike[str], default_name: str) -> Path:
    """The file an ``--out`` flag names: ``path`` itself, or ``path/default_name`` when
    ``path`` ends with a ``/`` or is an existing directory (a trailing ``/`` means a
    directory, created when missing)."""
    text = os.fspath(path)
    if text.endswith(("/", os.sep)) or Path(text).is_dir():
        return Path(text) / default_name
    return Path(text)


def fail(prog: str, message: object, code: int) -> int:
    """Print ``<prog>: error: <message>`` on one line to stderr; return ``code``."""
    text = " ".join(str(message).split()) or type(message).__name__
    print(f"{prog}: error: {text}", file=sys.stderr)
    return code


#: Exceptions that mean a failed check (exit 1) rather than bad input; the data layer adds its
#: checksum/format/download errors with :func:`add_check_errors`.
_CHECK_ERRORS: list[type[BaseException]] = [CheckFailed]


def add_check_errors(*types: type[BaseException]) -> None:
    """Register exception types that :func:`run` reports with exit code 1."""
    for t in types:
        if t not in _CHECK_ERRORS:
            _CHECK_ERRORS.append(t)


def run(fn: Callable[[argparse.Namespace], int | None], args: argparse.Namespace,
        prog: str = "kcpo-gym") -> int:
    """Run a subcommand with the convention above; returns the exit code. A warning it
    raises is printed as one line, ``<prog>: warning: <message>``, on stderr."""
    import warnings

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        print(f"{prog}: warning: {text}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = one_line
            return int(fn(args) or EXIT_OK)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except tuple(_CHECK_ERRORS) as exc:
        return fail(prog, exc, EXIT_FAILED)
    except (UserError, ValueError, TypeError, FileNotFoundError, PermissionError,
            IsADirectoryError, NotADirectoryError) as exc:
        return fail(prog, exc, EXIT_USAGE)
