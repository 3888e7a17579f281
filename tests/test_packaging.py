"""Packaging (SPEC §11): ``python -m build`` gives an sdist and a wheel built from it, ``twine
check`` passes on both, both carry the package data as real files (every committed board with its
data-budget sub-boards among them), and the wheel installed into a fresh venv outside the
checkout runs every env, dataset, zoo policy and the smoke leaderboard.

The fresh venv reuses the installed torch without downloading it: a ``.pth`` file puts a folder
on its path that links to torch's own top-level entries only (from torch's RECORD), so pip sees
torch as installed and installs every other declared requirement of the wheel (and torch's) into
the venv itself. Needs PyPI (or pip's cache) for the isolated build and those requirements.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import stat
import subprocess
import sys
import tarfile
import textwrap
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import pytest
import torch
from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub
from plugin_support import install_affine_plugin

import kcpo_gym
from kcpo_gym.data import list_datasets, shipped_datasets
from kcpo_gym.policies import zoo

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kcpo_gym"
EXTRAS = "mujoco,pymunk"  # the engine envs' extras: every registered id can be made


def _run(cmd: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True,
                          timeout=timeout, **kwargs)
    assert proc.returncode == 0, (f"{cmd} exited {proc.returncode}\n{proc.stdout[-4000:]}\n"
                                  f"{proc.stderr[-4000:]}")
    return proc


def _expected_data() -> dict[str, dict]:
    """Package-relative path -> {"size", "sha256"} (or ``{}`` when only presence is checked) of
    every data file a distribution must carry, read from the checkout's manifests (every
    dataset of the manifest that ships: all but the T=20 sets, which the remote serves)."""
    out: dict[str, dict] = {"py.typed": {}, "_datasets/manifest.json": {},
                            "_datasets/references.json": {},
                            "_datasets/box_references.json": {}, "_zoo/manifest.json": {}}
    datasets = json.loads((PACKAGE / "_datasets" / "manifest.json").read_text())["datasets"]
    datasets = {i: e for i, e in datasets.items() if i in shipped_datasets()}
    # the T=20 sets (5), the dense mpc sets (4), the mpc families' OOD curves (8) and the
    # box-randomized sets (4) stay out
    assert len(datasets) == len(shipped_datasets()) == len(list_datasets()) - 21
    zoo = json.loads((PACKAGE / "_zoo" / "manifest.json").read_text())["policies"]
    for folder, entries in (("_datasets", datasets), ("_zoo", zoo)):
        for entry in entries.values():
            out[f"{folder}/{entry['file']}"] = {"size": entry["size"], "sha256": entry["sha256"]}
    xml = sorted(p.relative_to(PACKAGE).as_posix() for p in (PACKAGE / "envs" / "assets").glob(
        "*.xml"))
    assert xml, "no MJCF in kcpo_gym/envs/assets"
    out.update({name: {} for name in xml})
    assert any(name.endswith(".h5") for name in out) and any(
        name.endswith(".safetensors") for name in out)
    return out


def _board_files() -> dict[str, set[str]]:
    """Per committed board of ``leaderboards/``: the paths (relative to ``leaderboards/``) a
    distribution must carry, ``leaderboard.*`` and ``runs/*.json``, of the board and of each
    data-budget sub-board ``budget/K<k>/``."""
    out = {}
    for board in sorted(p for p in (ROOT / "leaderboards").iterdir() if p.is_dir()):
        files = [*board.glob("leaderboard.*"), *board.glob("runs/*.json"),
                 *board.glob("expert_timing.json"),
                 *board.glob("budget/K*/leaderboard.*"), *board.glob("budget/K*/runs/*.json")]
        out[board.name] = {f.relative_to(board.parent).as_posix() for f in files}
    return out


@pytest.fixture(scope="module")
def dists(tmp_path_factory):
    """``python -m build``: the sdist, then the wheel built from that sdist (isolated build)."""
    out = tmp_path_factory.mktemp("dist")
    t0 = time.perf_counter()
    _run([sys.executable, "-m", "build", "--outdir", out, ROOT], timeout=600)
    seconds = time.perf_counter() - t0
    wheels, sdists = sorted(out.glob("*.whl")), sorted(out.glob("*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, sorted(out.iterdir())
    version = kcpo_gym.__version__
    assert wheels[0].name == f"kcpo_gym-{version}-py3-none-any.whl"
    assert sdists[0].name == f"kcpo_gym-{version}.tar.gz"
    print(f"\nbuild: {seconds:.1f} s; wheel {wheels[0].stat().st_size / 1e6:.2f} MB, "
          f"sdist {sdists[0].stat().st_size / 1e6:.2f} MB")
    return {"wheel": wheels[0], "sdist": sdists[0]}


def test_twine_check_passes_on_both(dists):
    proc = _run([sys.executable, "-m", "twine", "check", "--strict", dists["wheel"],
                 dists["sdist"]], timeout=120)
    assert proc.stdout.count("PASSED") == 2, proc.stdout


def test_wheel_carries_the_package_data_as_real_files(dists):
    version = kcpo_gym.__version__
    info = f"kcpo_gym-{version}.dist-info"
    with zipfile.ZipFile(dists["wheel"]) as whl:
        members = {m.filename: m for m in whl.infolist()}
        links = [n for n, m in members.items() if stat.S_ISLNK(m.external_attr >> 16)]
        assert not links, f"symlink entries in the wheel: {links}"
        assert {n.split("/")[0] for n in members} == {"kcpo_gym", info}
        expected = _expected_data()
        assert {n for n in members if n.endswith(".h5")} == {
            f"kcpo_gym/{n}" for n in expected if n.endswith(".h5")}  # no dataset beyond those
        for name, want in expected.items():
            path = f"kcpo_gym/{name}"
            assert path in members, f"the wheel lacks {path}"
            if want:
                data = whl.read(path)
                assert len(data) == want["size"], path
                assert hashlib.sha256(data).hexdigest() == want["sha256"], path
        assert f"{info}/licenses/LICENSE" in members
        # every committed board: run files, JSON, CSV, markdown and page as in the checkout, its
        # data-budget sub-boards budget/K<k>/ the same; no PNG
        boards = _board_files()
        assert {"paper-T10", "mpc-T10", "mpc-T10-v1"} <= set(boards)
        assert {n.split("/")[2] for n in members if n.startswith("kcpo_gym/_leaderboards/")
                } == set(boards)
        for board, want in boards.items():
            got = {n for n in members if n.startswith(f"kcpo_gym/_leaderboards/{board}/")}
            assert got == {f"kcpo_gym/_leaderboards/{n}" for n in want} and want, board
            for name in want:
                if name.endswith("leaderboard.json"):
                    assert whl.read(f"kcpo_gym/_leaderboards/{name}") == (
                        ROOT / "leaderboards" / name).read_bytes(), name
        budget = {n for n in boards["mpc-T10-v1"] if "/budget/" in n}
        for k in ("K10", "K30"):  # the sub-boards: board files and every run
            sub = ROOT / "leaderboards" / "mpc-T10-v1" / "budget" / k
            assert f"mpc-T10-v1/budget/{k}/leaderboard.json" in budget
            assert sum(n.startswith(f"mpc-T10-v1/budget/{k}/runs/") for n in budget) == len(
                list(sub.glob("runs/*.json"))) > 0
        metadata = whl.read(f"{info}/METADATA").decode()
    assert f"\nVersion: {version}\n" in metadata
    assert "\nLicense-Expression: MIT\n" in metadata
    assert "Requires-Dist: torch" in metadata


def test_sdist_carries_the_package_data_as_real_files(dists):
    top = f"kcpo_gym-{kcpo_gym.__version__}"
    with tarfile.open(dists["sdist"]) as sdist:
        members = {m.name: m for m in sdist.getmembers()}
    links = [n for n, m in members.items() if m.issym() or m.islnk()]
    assert not links, f"link entries in the sdist: {links}"
    for name in ("LICENSE", "CHANGELOG.md", "README.md", "setup.cfg", "pyproject.toml",
                 "MANIFEST.in", "kcpo_gym/__init__.py"):
        assert f"{top}/{name}" in members, name
    for name, want in _expected_data().items():
        member = members.get(f"{top}/kcpo_gym/{name}")
        assert member is not None and member.isfile(), f"the sdist lacks kcpo_gym/{name}"
        if want:
            assert member.size == want["size"], name
    for name in set().union(*_board_files().values()):  # the boards, budget sub-boards too
        member = members.get(f"{top}/kcpo_gym/_leaderboards/{name}")
        assert member is not None and member.isfile(), f"the sdist lacks {name}"


def test_license_and_changelog():
    assert (ROOT / "LICENSE").read_text().startswith("MIT License\n\nCopyright (c) 2026 the "
                                                     "kcpo-gym authors\n")
    assert "license_expression = MIT\n" in (ROOT / "setup.cfg").read_text()
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"\n## {kcpo_gym.__version__}\n" in changelog


def _torch_only_dir(target: Path) -> Path:
    """A folder linking to the installed torch's own top-level entries (its RECORD's), nothing
    else of the environment it lives in."""
    dist = importlib.metadata.distribution("torch")
    site = Path(dist.locate_file(""))
    tops = {Path(f).parts[0] for f in dist.files or () if Path(f).parts[0] != ".."}
    assert "torch" in tops and any(t.endswith(".dist-info") for t in tops), tops
    target.mkdir()
    for name in sorted(tops):
        (target / name).symlink_to(site / name)
    return target


CHECK = textwrap.dedent("""
    import json, os, sys
    from pathlib import Path

    import gymnasium as gym
    import numpy as np
    import torch

    import kcpo_gym
    import kcpo_gym.data as kd
    from kcpo_gym.leaderboard.references import references
    from kcpo_gym.policies import load_pretrained, zoo

    home = Path(os.environ["KCPO_GYM_HOME"])
    ids = sorted(i for i in gym.registry if i.startswith("KCPO/"))
    for env_id in ids:
        env = gym.make(env_id)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
    datasets = {}
    for dataset_id in kd.shipped_datasets():
        ds = kd.load(dataset_id)
        datasets[dataset_id] = {"source": ds.source, "path": str(ds.path),
                                "rows": int(sum(ds.counts.values()))}
    # published, not shipped (the T=20 sets): not found offline, then from the Hub on loopback at
    # its commit; a tampered cached copy is refused (skipped) and fetched again
    remote_datasets = {}
    for dataset_id in sorted(set(kd.list_datasets()) - set(kd.shipped_datasets())):
        try:
            kd.load(dataset_id)
            remote_datasets[dataset_id] = "found offline"
        except kd.DatasetNotFoundError:
            ds = kd.load(dataset_id, remote=os.environ["REMOTE_FOR_TEST"], progress=False)
            remote_datasets[dataset_id] = ds.source
    import warnings
    t20 = sorted(remote_datasets)[0]
    cached = kd.registry.cache_dir() / kd.get_entry(t20).file
    data = bytearray(cached.read_bytes()); data[-1] ^= 0xFF; cached.write_bytes(bytes(data))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = kd.load(t20, remote=os.environ["REMOTE_FOR_TEST"], progress=False)
    tampered = [ds.source, any("skipping cache copy" in str(w.message) for w in caught)]
    from kcpo_gym.leaderboard.published import resolve_board
    from kcpo_gym.leaderboard.schema import read_board
    board = Path(resolve_board("paper-T10"))
    board_runs = [str(board), len(read_board(board)["rows"]), len(list(board.glob("runs/*.json")))]
    pretrained = {}
    for key in zoo.read_manifest():
        entry = zoo.parse_zoo_id(key)
        p = load_pretrained(entry.policy, entry.env_id, entry.horizon)
        pretrained[key] = [p.name, p.env_id, p.horizon]
    p = load_pretrained("kcpo", "KCPO/Pendulum-v0")
    x = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, -1.0]])
    lo, hi = torch.tensor([[-0.3], [-2.0]]), torch.tensor([[0.8], [0.5]])
    u = p.plan(x, lo, hi)
    inside = bool(((u >= lo[:, None]) & (u <= hi[:, None])).all())
    references("pendulum/boxddp-T10-v0")
    print(json.dumps({
        "kcpo_gym": kcpo_gym.__file__, "version": kcpo_gym.__version__, "torch": torch.__file__,
        "ids": ids, "datasets": datasets, "remote_datasets": remote_datasets,
        "pretrained": pretrained,
        "plan": [list(u.shape), inside],
        "references_computed": (home / "references").exists(),
        "tampered": tampered, "board": board_runs,
        "zoo_dir": str(zoo.shipped_dir()),
    }))
""")


def test_wheel_installs_into_a_fresh_venv_and_runs_outside_the_checkout(dists, tmp_path):
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}, lifetime=1800) as hub:
        _check_wheel(dists, tmp_path, hub)


def _check_wheel(dists, tmp_path, hub):
    assert not tmp_path.resolve().is_relative_to(ROOT)
    t0 = time.perf_counter()
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], timeout=120)
    python = venv / "bin" / "python"
    purelib = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                        timeout=60).stdout.strip())
    assert purelib.is_relative_to(venv)
    torch_dir = _torch_only_dir(tmp_path / "torch-only")
    (purelib / "_kcpo_gym_test_torch.pth").write_text(f"{torch_dir}\n")

    env = {k: v for k, v in os.environ.items()
           if k not in {"PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "KCPO_GYM_REMOTE"}}
    env.update(PYTHONNOUSERSITE="1", KCPO_GYM_HOME=str(tmp_path / "home"),
               REMOTE_FOR_TEST=f"hf://{DATASET_REPO}@{hub.commit('dataset', DATASET_REPO)}",
               HF_ENDPOINT=hub.url, HF_HUB_DISABLE_TELEMETRY="1", HF_HOME=str(tmp_path / "hf"),
               SDL_VIDEODRIVER="dummy", MPLBACKEND="Agg", PYGAME_HIDE_SUPPORT_PROMPT="1",
               PATH=f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}")
    pip = _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-input",
                f"{dists['wheel']}[{EXTRAS}]"], timeout=600, env=env)
    assert "Requirement already satisfied: torch>=" in pip.stdout, pip.stdout
    assert not list(purelib.glob("torch*")), "pip installed a torch of its own"
    t_install = time.perf_counter() - t0

    work = tmp_path / "work"
    work.mkdir()
    (work / "check.py").write_text(CHECK)
    result = json.loads(_run([python, "check.py"], timeout=600, cwd=work, env=env
                             ).stdout.strip().splitlines()[-1])
    site = purelib / "kcpo_gym"
    assert Path(result["kcpo_gym"]) == site / "__init__.py"  # the wheel's, not the checkout's
    assert Path(result["torch"]).parent.parent == torch_dir  # the installed torch, linked
    assert Path(result["torch"]).resolve().is_relative_to(Path(torch.__file__).parents[1])
    assert result["version"] == kcpo_gym.__version__
    here = sorted(i for i in gym.registry if i.startswith("KCPO/"))
    assert result["ids"] == here  # the engine variants too: the wheel's extras bring them
    assert {"KCPO/Pendulum-v0", "KCPO/ReacherMujoco-v0", "KCPO/CartpoleSwingUpPymunk-v0"} <= set(
        here)
    assert sorted(result["datasets"]) == sorted(shipped_datasets())
    unshipped = sorted(set(list_datasets()) - set(shipped_datasets()))
    assert result["remote_datasets"] == {i: "remote" for i in unshipped}
    assert sum("-T20-" in i for i in unshipped) == 5
    for dataset_id, got in result["datasets"].items():
        assert got["source"] == "shipped" and got["rows"] > 0, dataset_id
        assert Path(got["path"]).parent == site / "_datasets", dataset_id
    assert sorted(result["pretrained"]) == sorted(zoo.read_manifest()) != []
    assert Path(result["zoo_dir"]) == site / "_zoo"
    assert result["plan"] == [[2, 10, 1], True]
    assert result["references_computed"] is False  # read from the wheel's references.json
    assert result["tampered"] == ["remote", True]
    assert Path(result["board"][0]) == site / "_leaderboards" / "paper-T10"
    assert result["board"][1:] == [16, 160]
    assert any(r[1].startswith(f"/datasets/{DATASET_REPO}/resolve/") for r in hub.requests)

    copied = tmp_path / "baseline-board"
    _run([venv / "bin" / "kcpo-gym", "leaderboard", "run", "--baseline", "paper-T10", "--out",
          copied, "--no-progress", "--no-html"], timeout=900, cwd=work, env=env)
    assert json.loads((copied / "leaderboard.json").read_text())["protocol"]["runs_reused"] == 160
    # the dense board by name, its whole protocol (batch 250, the data budget) carried to a
    # plug-in: --no-run writes the board and both sub-boards of the reused runs, partial
    dense = tmp_path / "dense-board"
    site = install_affine_plugin(tmp_path / "plugin-site")
    _run([venv / "bin" / "kcpo-gym", "leaderboard", "run", "--baseline", "mpc-T10-v1",
          "--policies", "affine", "--no-run", "--no-progress", "--no-figures", "--out", dense],
         timeout=300, cwd=work, env={**env, "PYTHONPATH": str(site)})
    proto = json.loads((dense / "leaderboard.json").read_text())["protocol"]
    assert (proto["batch_size"], proto["budget"]["episodes"], proto["runs_reused"]) == \
        (250, [10, 30], 160)
    assert proto["policies"][-1] == "affine" and proto["partial"].startswith("160 of 200")
    for k in ("K10", "K30"):
        sub = json.loads((dense / "budget" / k / "leaderboard.json").read_text())["protocol"]
        assert sub["runs"] == 48 and sub["partial"].startswith("48 of 60"), k

    out = tmp_path / "board"
    _run([venv / "bin" / "kcpo-gym", "leaderboard", "run", "--preset", "smoke", "--envs",
          "pendulum", "--out", out, "--no-progress"], timeout=900, cwd=work, env=env)
    board = json.loads((out / "leaderboard.json").read_text())
    assert {r["env_id"] for r in board["rows"]} == {"KCPO/Pendulum-v0"}
    assert {r["policy"] for r in board["rows"]} >= {"kcpo", "reflexnet", "riccatinet", "rnn"}
    print(f"\nfresh venv: install {t_install:.1f} s, checks and smoke leaderboard "
          f"{time.perf_counter() - t0 - t_install:.1f} s")
