"""Verified downloads: stream to ``<name>.part``, resume or restart, rename once the sha256 fits.

:func:`fetch` copies one URL (``http://``, ``https://`` or ``file://``) to a destination path:

* the bytes go to ``<dest>.part`` in the destination's directory (fsynced after every attempt);
  the final name is only ever created by :func:`kcpo_gym.core.files.commit` (fsync, rename, fsync
  of the directory) after the size and sha256 match, so no partial or corrupt file appears under
  it;
* an interrupted transfer (connection dropped, timeout, short body, HTTP 5xx) is retried up to
  ``retries`` times; each retry resumes with an HTTP ``Range`` request from the bytes already in the
  ``.part`` file when the server answers ``206 Partial Content``, and restarts from zero when it
  ignores the range (``200``) or rejects it (``416``). A ``.part`` left by an earlier, failed call
  is resumed the same way;
* a size or sha256 mismatch deletes the ``.part`` file; if the bad bytes came partly from a resumed
  transfer, it restarts once from scratch, otherwise it raises :class:`ChecksumError`;
* concurrent downloads of one file (several processes) are serialised with
  :func:`kcpo_gym.core.files.file_lock` on the destination (``.<name>.lock``, POSIX only), so they
  never share the ``.part`` file;
* a progress bar (tqdm) is shown on a terminal; ``progress=False`` hides it, ``True`` forces it.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import re
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from kcpo_gym.core.files import commit, file_lock, sha256_file

from .errors import ChecksumError, DownloadError

__all__ = ["fetch", "remote_url", "part_path", "CHUNK_SIZE"]

CHUNK_SIZE = 1 << 16
_CONTENT_RANGE = re.compile(r"^bytes\s+(\d+)-(\d+)/(\d+|\*)$")


class _Transient(Exception):
    """A failure worth retrying (the .part file keeps what arrived)."""


class _Restart(Exception):
    """The .part file must be discarded and the transfer restarted (does not count as a retry)."""


def part_path(dest: Path) -> Path:
    """Where the bytes of an unfinished download of ``dest`` live."""
    return dest.with_name(dest.name + ".part")


def remote_url(remote: str, file_name: str) -> str:
    """The URL of ``file_name`` on ``remote``: ``<remote>/<file_name>``.

    ``remote`` is an ``http(s)://`` or ``file://`` URL, or a local directory path.
    """
    if not isinstance(remote, str) or not remote.strip():
        raise ValueError(f"remote: expected a URL (http://, https://, file://), got {remote!r}")
    remote = remote.strip()
    scheme = urllib.parse.urlsplit(remote).scheme.lower()
    if scheme in ("http", "https", "file"):
        return remote.rstrip("/") + "/" + urllib.parse.quote(file_name)
    if scheme == "" or (len(scheme) == 1 and os.name == "nt"):  # a path (or a Windows drive)
        return Path(remote).expanduser().resolve().as_uri() + "/" + urllib.parse.quote(file_name)
    raise ValueError(
        f"remote {remote!r}: unsupported scheme {scheme!r} (use http://, https:// or file://)"
    )


def _progress_enabled(progress: bool | None) -> bool:
    if progress is not None:
        return bool(progress)
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


class _Bar:
    """A tqdm bar when enabled and available, else nothing."""

    def __init__(self, enabled: bool, total: int | None, initial: int, desc: str):
        self._bar: Any = None
        if enabled:
            try:
                from tqdm.auto import tqdm

                self._bar = tqdm(
                    total=total,
                    initial=initial,
                    unit="B",
                    unit_scale=True,
                    unit_divisor=1024,
                    desc=desc,
                    leave=False,
                    file=sys.stderr,
                )
            except ImportError:
                self._bar = None

    def update(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _copy(src: BinaryIO, fh: BinaryIO, bar: _Bar, limit: int | None) -> int:
    """Copy src to fh; stop early once more than ``limit`` bytes arrived (the file is wrong
    anyway)."""
    n = 0
    while True:
        block = src.read(CHUNK_SIZE)
        if not block:
            return n
        fh.write(block)
        n += len(block)
        bar.update(len(block))
        if limit is not None and n > limit:
            return n


def _open_http(url: str, offset: int, timeout: float) -> Any:
    from kcpo_gym import __version__

    headers = {"User-Agent": f"kcpo-gym/{__version__}", "Accept-Encoding": "identity"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    req = urllib.request.Request(url, headers=headers)
    try:
        return urllib.request.urlopen(req, timeout=timeout)  # noqa: S310 - scheme checked
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and offset:
            raise _Restart from None
        if exc.code >= 500 or exc.code in (408, 429):
            raise _Transient(f"HTTP {exc.code} {exc.reason}") from None
        raise DownloadError(f"download of {url} failed: HTTP {exc.code} {exc.reason}") from None
    except urllib.error.URLError as exc:
        raise _Transient(f"cannot connect ({exc.reason})") from None
    except (OSError, http.client.HTTPException) as exc:
        raise _Transient(f"no response ({type(exc).__name__}: {exc})") from None


def _write_part(part: Path, resumed: bool, src: BinaryIO, bar: _Bar, limit: int | None,
                transient: tuple[type[BaseException], ...], what: Callable[[BaseException], str]
                ) -> int:
    """Copy ``src`` into ``part`` (appending when resuming), flushed to disk even on failure; a
    ``transient`` error while copying becomes a retryable :class:`_Transient` saying ``what``."""
    with open(part, "ab" if resumed else "wb") as fh:
        try:
            return _copy(src, fh, bar, limit)
        except transient as exc:
            raise _Transient(what(exc)) from None
        finally:
            fh.flush()
            os.fsync(fh.fileno())


def _transfer_http(
    url: str, part: Path, expected: int | None, timeout: float, bar_on: bool, desc: str
) -> bool:
    """One attempt; returns whether it appended to existing bytes (a resume)."""
    offset = part.stat().st_size if part.exists() else 0
    resp = _open_http(url, offset, timeout)
    with resp:
        resumed = False
        if offset and resp.status == 206:
            m = _CONTENT_RANGE.match(resp.headers.get("Content-Range", "").strip())
            if not m or int(m.group(1)) != offset:
                raise _Restart
            resumed = True
        elif resp.status != 200:
            raise DownloadError(f"download of {url} failed: unexpected HTTP status {resp.status}")
        else:
            offset = 0  # the server sends the whole file (no Range support): restart
        length = resp.headers.get("Content-Length")
        length = int(length) if length and length.strip().isdigit() else None
        total = (
            expected if expected is not None else (offset + length if length is not None else None)
        )
        bar = _Bar(bar_on, total, offset, desc)
        try:
            got = _write_part(
                part, resumed, resp, bar, None if expected is None else expected - offset,
                (TimeoutError, OSError, http.client.HTTPException),
                lambda exc: f"connection lost ({type(exc).__name__}: {exc})",
            )
        finally:
            bar.close()
        overlong = expected is not None and offset + got > expected
        if length is not None and got < length and not overlong:
            raise _Transient(f"connection closed after {got} of {length} bytes")
    return resumed


def _transfer_file(url: str, part: Path, expected: int | None, bar_on: bool, desc: str) -> bool:
    parsed = urllib.parse.urlsplit(url)
    if parsed.netloc not in ("", "localhost"):
        raise DownloadError(f"download of {url} failed: file:// URLs must name a local path")
    src = Path(urllib.request.url2pathname(urllib.parse.unquote(parsed.path)))
    try:
        fin = open(src, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise DownloadError(f"download of {url} failed: {src} does not exist") from None
    except OSError as exc:
        raise DownloadError(f"download of {url} failed: cannot read {src} ({exc})") from None
    with fin:
        size = os.fstat(fin.fileno()).st_size
        offset = part.stat().st_size if part.exists() else 0
        resumed = 0 < offset <= size
        if resumed:
            fin.seek(offset)
        else:
            offset = 0
        bar = _Bar(bar_on, expected if expected is not None else size, offset, desc)
        try:
            _write_part(part, resumed, fin, bar, None if expected is None else expected - offset,
                        (OSError,), lambda exc: f"read failed ({exc})")
        finally:
            bar.close()
    return resumed


def fetch(
    url: str,
    dest: str | os.PathLike[str],
    *,
    sha256: str,
    size: int | None = None,
    force: bool = False,
    retries: int = 3,
    timeout: float = 60.0,
    progress: bool | None = None,
    desc: str | None = None,
) -> Path:
    """Download ``url`` to ``dest``, verified against ``sha256`` (and ``size`` when given).

    An existing ``dest`` with the right checksum is kept unless ``force``. Raises
    :class:`ChecksumError` on a mismatch (nothing under ``dest``, no ``.part`` kept),
    :class:`DownloadError` when the transfer fails ``retries + 1`` times (the ``.part`` file is kept
    so that a later call resumes) or the server refuses the file (HTTP 4xx), ``ValueError`` for an
    unsupported URL.
    """
    dest = Path(os.fspath(dest))
    sha256 = sha256.lower()
    scheme = urllib.parse.urlsplit(url).scheme.lower()
    if scheme not in ("http", "https", "file"):
        raise ValueError(f"url {url!r}: unsupported scheme (use http://, https:// or file://)")
    if retries < 0:
        raise ValueError(f"retries: expected >= 0, got {retries}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = part_path(dest)
    bar_on = _progress_enabled(progress)
    desc = desc or dest.name
    with file_lock(dest):
        if dest.exists() and not force:
            if (size is None or dest.stat().st_size == size) and sha256_file(dest) == sha256:
                return dest
        if force and part.exists():
            part.unlink()
        failures = 0
        restarted_clean = False
        resumed_any = False
        while True:
            if part.exists() and size is not None and part.stat().st_size > size:
                part.unlink()  # stale leftover of another file version
            try:
                if part.exists() and size is not None and part.stat().st_size == size:
                    resumed_any = True  # complete leftover: just verify it
                elif scheme == "file":
                    resumed_any |= _transfer_file(url, part, size, bar_on, desc)
                else:
                    resumed_any |= _transfer_http(url, part, size, timeout, bar_on, desc)
            except _Restart:
                with contextlib.suppress(FileNotFoundError):
                    part.unlink()
                if restarted_clean:
                    raise DownloadError(
                        f"download of {url} failed: the server's answers to range requests are "
                        "inconsistent"
                    ) from None
                restarted_clean = True
                continue
            except _Transient as exc:
                failures += 1
                if failures > retries:
                    kept = part.stat().st_size if part.exists() else 0
                    raise DownloadError(
                        f"download of {url} failed after {failures} attempt(s): {exc}; "
                        f"{kept} bytes kept in {part}, a later download resumes from there"
                    ) from None
                continue
            got_size = part.stat().st_size
            if size is not None and got_size != size:
                problem = f"size {got_size} bytes, expected {size}"
            else:
                digest = sha256_file(part)
                problem = None if digest == sha256 else f"sha256 {digest}, expected {sha256}"
            if problem is None:
                return commit(part, dest)
            part.unlink()
            if resumed_any and not restarted_clean:
                restarted_clean = True  # the resumed bytes may be stale: one clean restart
                resumed_any = False
                continue
            raise ChecksumError(
                f"{url}: downloaded file does not match the manifest ({problem}); "
                f"nothing was written to {dest}"
            )
