import os
import types

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

# One thread: the suite's tensors are tiny, where thread hand-offs cost more than the work (and
# results then match the leaderboard's one-thread runs).
torch.set_num_threads(1)

DATA_ID = "pendulum/boxddp-T10-v0"


@pytest.fixture
def isolated_data(tmp_path, monkeypatch):
    """Isolated dataset locations: a shipped dir holding only a manifest with one synthetic
    published entry (``DATA_ID``), a remote dir holding its file, and an empty home/cache."""
    from data_support import make_published_dataset, manifest_with

    from kcpo_gym.data import registry as reg
    from kcpo_gym.data.manifest import write_manifest

    remote = tmp_path / "remote"
    remote.mkdir()
    path, entry = make_published_dataset(remote, DATA_ID, seed=1)
    shipped = tmp_path / "shipped"
    write_manifest(shipped / "manifest.json", manifest_with({DATA_ID: entry}))
    monkeypatch.setattr(reg, "shipped_dirs", lambda: [shipped])
    home = tmp_path / "home"
    monkeypatch.setenv("KCPO_GYM_HOME", str(home))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    previous = reg.set_generator(None)
    yield types.SimpleNamespace(
        remote=remote,
        file=path,
        entry=entry,
        shipped=shipped,
        home=home,
        cache=home / "datasets" / entry["file"],
        generated=home / "datasets" / "generated" / entry["file"],
    )
    reg.set_generator(previous)


@pytest.fixture
def generating_home(tmp_path, monkeypatch):
    """The real entry-point generators with an empty home, no remote and no manifest (a test
    shrinks the protocol it generates); yields ``tmp_path``."""
    from kcpo_gym import data as kd

    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    monkeypatch.setattr(kd.registry, "shipped_dirs", lambda: [])
    previous = kd.set_generator(None)
    yield tmp_path
    kd.set_generator(previous)
