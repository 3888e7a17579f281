"""The journals of temporary names: every file a sweep or a re-scoring writes into a board goes
through a temporary name listed, and flushed to disk, before the file is created, so that a
command killed mid-write is cleaned up (or finished) by the next one in that directory, which
touches only the names listed (inside the board once resolved, ending in ``.tmp``) and never
matches a pattern (a user's ``.draft.tmp.md`` is never touched).

- :class:`TemporaryNames` — a sweep's journal (``.leaderboard-temporaries``): each file is
  renamed into place on its own; a killed sweep's leftovers are removed.
- :func:`replace_all` and :func:`recover` — a re-scoring's journal (:data:`JOURNAL_NAME`):
  a set of files replaced as a whole or not at all; a killed replacement is rolled forward
  when its journal was marked committed, else undone.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import IO, Any

from kcpo_gym.core.files import commit, file_lock

__all__ = ["JOURNAL_NAME", "TemporaryNames", "recover", "recover_pending", "replace_all"]

#: The journal of a board being replaced (:func:`replace_all`), under the board's directory.
JOURNAL_NAME = ".rescore-journal"
_COMMITTED = "commit"


def _token() -> str:
    """The part of a temporary name that makes it this process's own: pid and random hex."""
    return f"{os.getpid()}-{secrets.token_hex(6)}"


def _temporary(target: Path, token: str) -> Path:
    """The temporary name beside ``target`` (its folder created if missing)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    return target.parent / f".{target.name}.{token}.tmp"


def _listed(text: str, root: Path) -> Path | None:
    """The temporary a journal line names, resolved (its folder's links and ``..`` followed,
    the name itself kept, so a listed link is removed, never what it points to), when it ends in
    ``.tmp`` and lies inside the resolved board ``root``; else ``None`` (never touched)."""
    if not text:
        return None
    path = Path(text)
    if not path.name.endswith(".tmp"):
        return None
    resolved = path.parent.resolve() / path.name
    return resolved if resolved.is_relative_to(root) else None


def _log(fh: IO[str], line: str) -> None:
    """Append ``line`` to an open journal and flush it to disk, before what it names exists."""
    fh.write(f"{line}\n")
    fh.flush()
    os.fsync(fh.fileno())


class TemporaryNames:
    """The exact temporary files a sweep creates, journaled before each is created, so that a
    sweep killed mid-write is cleaned up by the next one without matching any pattern (a
    user's ``.draft.tmp.md`` is never touched)."""

    def __init__(self, path: Path):
        self.path = path

    def remove_leftovers(self) -> None:
        """Remove the temporaries a killed sweep listed, then the list."""
        if not self.path.is_file():
            return
        root = self.path.parent.resolve()
        for line in self.path.read_text(encoding="utf-8").splitlines():
            name = _listed(line, root)
            if name is not None:
                name.unlink(missing_ok=True)
        self.path.unlink()

    def write(self, target: Path, data: bytes) -> Path:
        """Write ``data`` to ``target`` atomically through a journaled temporary name."""
        tmp = _temporary(target, _token())
        with open(self.path, "a", encoding="utf-8") as fh:
            _log(fh, str(tmp))
        try:
            with open(tmp, "xb") as fh:
                fh.write(data)
            return commit(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def write_json(self, target: Path, value: Any) -> Path:
        return self.write(target, (json.dumps(value, indent=2) + "\n").encode())

    def close(self) -> None:
        """Every temporary was renamed or removed: drop the list."""
        self.path.unlink(missing_ok=True)


def _stage(tmp: Path, data: bytes) -> None:
    """Write one staged file (a new name: ``x`` mode) and flush it to disk."""
    with open(tmp, "xb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def replace_all(out: Path, files: dict[str, bytes]) -> None:
    """Replace the files ``{path relative to out: bytes}`` as a whole: each is written to a
    temporary name beside its target, listed in the journal ``out/.rescore-journal`` before it
    is created; when all are written the journal is marked committed, and only then are they
    renamed into place. If a write fails, the temporaries and the journal are removed and the
    old files stay; if the process dies, :func:`recover` finishes the job (committed) or
    removes the temporaries (not committed)."""
    journal = out / JOURNAL_NAME
    token = _token()
    staged: list[tuple[Path, Path]] = []
    try:
        with open(journal, "x", encoding="utf-8") as fh:
            for rel, data in files.items():
                target = out / rel
                tmp = _temporary(target, token)
                _log(fh, f"{tmp}\t{target}")
                staged.append((tmp, target))
                _stage(tmp, data)
            _log(fh, _COMMITTED)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        journal.unlink(missing_ok=True)
        raise
    for tmp, target in staged:  # committed: from here on, a crash is rolled forward
        commit(tmp, target)
    journal.unlink()


def recover(out_dir: str | os.PathLike[str]) -> bool:
    """Finish or undo a board replacement that a killed process left in ``out_dir``
    (:func:`replace_all`): rename the staged files into place when the journal is committed,
    else remove them. Only the names the journal lists (inside ``out_dir``, ending in
    ``.tmp``) are touched. Returns whether there was one."""
    out = Path(out_dir)
    journal = out / JOURNAL_NAME
    if not journal.is_file():
        return False
    lines = journal.read_text(encoding="utf-8").splitlines()
    committed = bool(lines) and lines[-1] == _COMMITTED
    root = out.resolve()
    for line in lines:
        tmp_text, sep, target_text = line.partition("\t")
        if not sep:
            continue
        tmp, target = _listed(tmp_text, root), Path(target_text).resolve()
        if tmp is None or not target.is_relative_to(root):
            continue
        if committed and tmp.is_file():
            commit(tmp, target)
        else:
            tmp.unlink(missing_ok=True)
    journal.unlink()
    return True


def recover_pending(out_dir: str | os.PathLike[str]) -> bool:
    """:func:`recover` for a reader (``show``): only when ``out_dir`` holds a journal (a board
    without one, a read-only installed board say, is never written), and then under the lock a
    sweep and a re-scoring hold on the board (``file_lock(out_dir / "leaderboard")``), so that a
    re-scoring still running is waited for, never undone. Returns whether one was recovered."""
    out = Path(out_dir)
    if not (out / JOURNAL_NAME).is_file():
        return False
    with file_lock(out / "leaderboard"):
        return recover(out)
