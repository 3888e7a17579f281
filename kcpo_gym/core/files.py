"""The one way kcpo-gym writes files: atomically, durably, safe when processes meet.

* :func:`atomic_path` — a context manager that yields a unique temporary path beside the target;
  on success the temporary file is fsynced and renamed onto the target (then the directory is
  fsynced); on any failure it is removed. A killed writer never leaves a half-written file under
  the final name, and two writers never share a temporary name.
* :func:`write_bytes`, :func:`write_text`, :func:`write_json` — whole-file writes through it.
* :func:`commit` — the rename step alone, for a temporary file written elsewhere (a resumable
  download's ``.part`` file).
* :func:`file_lock` — an exclusive advisory lock (``flock`` on ``.<name>.lock`` beside the path)
  around work that several processes may do on the same file.
* :func:`sha256_file` — streamed hex sha256.
* :func:`probe_writable` — the one output-path check: create the folder, then create and remove
  a uniquely named file there (permission bits are not enough: ``/proc`` passes ``os.access``
  for root and refuses every new file).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "commit", "file_lock", "probe_writable", "sha256_file", "write_bytes",
           "write_json", "write_text"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(directory: Path) -> None:
    if os.name != "posix":
        return
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def commit(tmp: str | os.PathLike[str], target: str | os.PathLike[str]) -> Path:
    """fsync ``tmp``, give it ordinary permissions, rename it onto ``target`` and fsync the
    directory. Returns ``target`` as a Path."""
    tmp, target = Path(tmp), Path(target)
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are ordinary files
    os.replace(tmp, target)
    _fsync_dir(target.parent)
    return target


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a unique temporary path in ``target``'s directory (created if missing); commit it
    onto ``target`` when the block succeeds, delete it when it raises.

    ``suffix`` is appended to the temporary name (libraries that pick a format from the name,
    such as PIL, need the target's extension).
    """
    target = Path(os.fspath(target))
    if target.is_dir():
        raise IsADirectoryError(f"{target}: is a directory")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{suffix}",
                                dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        commit(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes(target: str | os.PathLike[str], data: bytes) -> Path:
    """Atomically replace ``target`` with ``data``."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text(target: str | os.PathLike[str], text: str) -> Path:
    """Atomically replace ``target`` with ``text`` (UTF-8)."""
    return write_bytes(target, text.encode("utf-8"))


def write_json(target: str | os.PathLike[str], obj: Any, indent: int | None = 2) -> Path:
    """Atomically write ``obj`` as JSON (sorted keys off, NaN refused, trailing newline)."""
    return write_text(target, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


@contextlib.contextmanager
def file_lock(path: str | os.PathLike[str]) -> Iterator[None]:
    """Hold an exclusive lock for work on ``path`` (blocking; ``.<name>.lock`` beside it).

    POSIX ``flock``: released when the block ends or the process dies. Elsewhere a no-op.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    path = Path(os.fspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def probe_writable(path: str | os.PathLike[str], *, is_dir: bool = False) -> Path:
    """Check, before any work, that a file can be written at ``path`` (``is_dir=True``: inside
    the folder ``path``); returns ``path`` as a Path.

    Creates the folder (and its parents) if missing, then creates and removes a uniquely named
    temporary file in it — the same operations :func:`atomic_path` will need. Raises
    ``IsADirectoryError`` (a file path that is a folder), ``NotADirectoryError`` (a folder path
    that is a file), ``PermissionError`` or another ``OSError``, each naming ``path``.
    """
    path = Path(os.fspath(path))
    folder = path if is_dir else path.parent
    if not is_dir and path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, not a file")
    if is_dir and path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{path}: is not a directory")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _named(exc, f"{path}: cannot create the folder {folder}") from None
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name or 'probe'}.", suffix=".probe",
                                    dir=folder)
    except OSError as exc:
        raise _named(exc, f"{path}: cannot write in {folder}") from None
    os.close(fd)
    try:
        os.unlink(name)
    except OSError as exc:
        raise _named(exc, f"{path}: cannot remove a file in {folder}") from None
    return path


def _named(exc: OSError, message: str) -> OSError:
    """``exc``'s type (PermissionError, FileNotFoundError, ...) with a one-line ``message``."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    return type(exc)(f"{message} ({reason})")
