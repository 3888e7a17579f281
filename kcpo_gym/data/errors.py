"""Exceptions of :mod:`kcpo_gym.data`. Every message names the file (or URL) and what is wrong."""

from __future__ import annotations

__all__ = [
    "DatasetFormatError",
    "ChecksumError",
    "DownloadError",
    "ManifestError",
    "GeneratorUnavailableError",
    "DatasetNotFoundError",
]


class DatasetFormatError(ValueError):
    """A file is not a valid kcpo-gym dataset: not HDF5, truncated, another layout, a newer
    ``format_version``, or arrays that break the schema."""


class ChecksumError(ValueError):
    """A file's size or sha256 differs from the manifest. Nothing is left under the final name."""


class DownloadError(OSError):
    """A download failed (network error, HTTP error status, unreadable remote) after its retries."""


class ManifestError(ValueError):
    """``datasets/manifest.json`` (or another manifest) breaks the manifest format."""


class GeneratorUnavailableError(RuntimeError):
    """``generate=True`` was asked for, but no dataset generator is registered or importable."""


class DatasetNotFoundError(FileNotFoundError):
    """No source (cache, shipped files, remote, generator) could provide a dataset; the message
    lists what was tried."""
