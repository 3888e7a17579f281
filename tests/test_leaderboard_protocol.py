"""The protocol is one value, a run's identity is the bytes it read, and boards are whole:

- :class:`~kcpo_gym.leaderboard.protocol.Protocol` is frozen, built from presets, recorded and
  read back by boards, and ``run(protocol, policies, out, executor, ...)`` takes it;
- a run records the sha256 of the file it loaded: a copy one ulp off the published bytes is
  other data (``published: false``, said on the board), which resume and ``--baseline`` refuse;
- ``--baseline`` carries the whole protocol (batch size, the data budget and its seeds), and a
  new policy gets the budget runs too;
- ``--no-run`` reads no dataset and counts stored failed runs (exit 1);
- ``rescore`` replaces a board and its budget sub-boards in one transaction, partial boards
  included;
- the committed dense board is rewritten from an empty home, with no remote, in seconds.
"""

import dataclasses
import inspect
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from plugin_support import install_affine_plugin

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard, policies
from kcpo_gym.cli import main
from kcpo_gym.data import open_dataset
from kcpo_gym.data.dataset import write_dataset
from kcpo_gym.leaderboard import protocol as run_protocol
from kcpo_gym.leaderboard.protocol import Protocol, build_protocol

ONE = dict(envs=["pendulum"], seeds=[0], epochs=1, tracks=("imitation",))
QUIET = dict(executor="local", progress=False, figures=False, html=False)
REPO = Path(__file__).resolve().parent.parent
DENSE = REPO / "leaderboards" / "mpc-T10-v1"


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    site = install_affine_plugin(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    assert "affine" in policies.list_policies()


# -- the protocol is one value ------------------------------------------------------------------
def test_the_protocol_is_one_frozen_value_that_boards_record_and_read_back():
    dense = build_protocol("mpc-dense")
    assert (dense.data, dense.epochs, dense.batch_size, dense.budget, dense.budget_seeds) == \
        ("mpc-dense", 40, 250, (10, 30), (0, 1, 2))
    assert dense.seeds == tuple(range(10)) and "closed_loop_curve" in dense.tracks
    with pytest.raises(dataclasses.FrozenInstanceError):
        dense.epochs = 3
    assert Protocol.from_record(dense.record()) == dense
    k10 = dense.budget_board(10, 100)
    assert (k10.episodes, k10.epochs, k10.seeds, k10.budget) == (10, 400, (0, 1, 2), ())
    # a board written before batch size and budget were fields ran with batch 100, no budget
    old = {k: v for k, v in build_protocol("paper").record().items() if k != "batch_size"}
    assert Protocol.from_record(old).batch_size == 100
    with pytest.raises(ValueError, match="seeds"):
        Protocol(envs=("pendulum",), seeds=(-1,), epochs=1)
    with pytest.raises(ValueError, match="episodes"):
        Protocol(envs=("pendulum",), seeds=(0,), epochs=1, budget=(10,))  # boxddp: no episodes
    assert build_protocol(envs=["pendulum"]).envs == ("KCPO/Pendulum-v0",)
    first = list(inspect.signature(leaderboard.run).parameters)[:4]
    assert first == ["protocol", "policies", "out_dir", "executor"]


def test_run_takes_the_protocol_whole_or_its_fields_never_both(tmp_path):
    proto = build_protocol(**ONE)
    board = leaderboard.run(proto, ["reflexnet"], tmp_path / "a", **QUIET)
    assert Protocol.from_record(board.board["protocol"]) == proto
    with pytest.raises(ValueError, match="protocol: given whole"):
        leaderboard.run(proto, ["reflexnet"], tmp_path / "b", epochs=2, **QUIET)
    with pytest.raises(TypeError, match="unexpected keyword"):
        leaderboard.run(policies=["reflexnet"], out_dir=tmp_path / "c", epoch=2, **QUIET)


# -- a run's identity is the bytes it read -------------------------------------------------------
def _one_ulp_off(source: Path, target: Path) -> None:
    """Write ``source``'s dataset to ``target`` with one label one ulp off: what a generation
    on a CPU whose last bits differ writes (a consistent file, other bytes)."""
    ds = open_dataset(source)
    splits = {name: {k: np.array(v) for k, v in ds[name].items()} for name in ds.splits}
    u = splits["train"]["u"]
    u[0, 0, 0] = np.nextafter(u[0, 0, 0], np.inf)
    write_dataset(target, splits, ds.metadata)


def test_a_copy_one_ulp_off_is_other_data(isolated_data, tmp_path, monkeypatch, capsys,
                                          plugin):
    from conftest import DATA_ID

    sweep = dict(policies=["reflexnet"], **ONE, **QUIET)
    # the published bytes (from the remote): the run says so
    monkeypatch.setenv("KCPO_GYM_REMOTE", isolated_data.remote.as_uri())
    published = leaderboard.run(out_dir=tmp_path / "published", **sweep)
    run = published.runs[0]
    assert run["dataset_sha256"] == isolated_data.entry["sha256"] and run["published"] is True
    assert "unpublished_data" not in published.board["protocol"]
    # a generated copy one ulp off, the only copy here: the run records its own bytes
    monkeypatch.delenv("KCPO_GYM_REMOTE")
    _one_ulp_off(isolated_data.cache, isolated_data.generated)
    isolated_data.cache.unlink()
    from kcpo_gym.core.files import sha256_file

    ulp = sha256_file(isolated_data.generated)
    assert ulp != isolated_data.entry["sha256"]
    other = leaderboard.run(out_dir=tmp_path / "other", **sweep)
    run = other.runs[0]
    assert run["dataset_sha256"] == ulp and run["published"] is False
    assert other.board["protocol"]["unpublished_data"] == [DATA_ID]
    assert other.board["protocol"]["dataset_sha256"] == {DATA_ID: ulp}
    assert "not the published bytes" in other.markdown
    # resume treats it as other data: the board of the published bytes is refused, one line
    args = ["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet", "--seeds",
            "0", "--epochs", "1", "--executor", "local", "--no-progress", "--no-figures",
            "--no-html"]
    assert main([*args, "--out", str(tmp_path / "published")]) == 2
    err = _one_line(capsys)
    assert "dataset_sha256" in err and "other bytes" in err
    # and so does --baseline
    del args[2:10]  # the protocol is the baseline's
    assert main([*args, "--policies", "affine", "--baseline", str(tmp_path / "published"),
                 "--out", str(tmp_path / "mine")]) == 2
    assert "dataset_sha256" in _one_line(capsys)


# -- --baseline carries the whole protocol, budget included --------------------------------------
@pytest.fixture(scope="module")
def budget_board(tmp_path_factory):
    """A small dense-like board on the shipped mpc set: batch 250, a data budget K=2 on one
    seed (50 epochs on 2 of the 100 train episodes), no checkpoints (as committed)."""
    out = tmp_path_factory.mktemp("budget") / "board"
    proto = Protocol(envs=("pendulum",), seeds=(0,), epochs=1, data="mpc",
                     tracks=("imitation",), batch_size=250, budget=(2,), budget_seeds=(0,))
    leaderboard.run(proto, ["reflexnet"], out, **QUIET)
    for checkpoints in out.rglob("checkpoints"):
        shutil.rmtree(checkpoints)
    return out


def test_baseline_carries_the_whole_protocol_and_a_new_policy_gets_the_budget_runs(
        budget_board, tmp_path, plugin, capsys):
    out = tmp_path / "mine"
    assert main(["leaderboard", "run", "--policies", "affine", "--baseline", str(budget_board),
                 "--executor", "local", "--no-progress", "--no-figures", "--no-html",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    main_runs = {p.name: json.loads(p.read_text()) for p in (out / "runs").glob("*.json")}
    assert set(main_runs) == {"pendulum__reflexnet__T10__seed0.json",
                              "pendulum__affine__T10__seed0.json"}
    mine = main_runs["pendulum__affine__T10__seed0.json"]
    assert (mine["batch_size"], mine["epochs"], mine["train_episodes"]) == (250, 1, None)
    k2 = {p.name: json.loads(p.read_text()) for p in (out / "budget" / "K2" / "runs").glob("*")}
    budget = k2["pendulum__affine__T10__seed0.json"]
    assert (budget["batch_size"], budget["epochs"], budget["train_episodes"]) == (250, 50, 2)
    assert k2["pendulum__reflexnet__T10__seed0.json"]["reused_from"] == \
        str(budget_board / "budget" / "K2")
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["protocol"]["budget"]["episodes"] == [2]
    # an explicit option that contradicts it: one line naming it, exit 2
    assert main(["leaderboard", "run", "--policies", "affine", "--baseline", str(budget_board),
                 "--batch-size", "100", "--out", str(tmp_path / "x")]) == 2
    assert "--batch-size 100 contradicts the baseline" in _one_line(capsys)


def test_every_published_board_resolves_by_name_with_its_whole_protocol():
    from kcpo_gym.leaderboard.sweep import sweep_protocol

    dense = sweep_protocol(baseline="mpc-T10-v1")
    assert dense == build_protocol("mpc-dense")
    assert sweep_protocol(baseline="paper-T10") == build_protocol("paper")
    assert sweep_protocol(baseline="mpc-T10").data == "mpc"
    assert sweep_protocol(baseline="mpc-boxes-T10-v0") == build_protocol("mpc-boxes")


# -- failures are never dropped; rescore is one transaction --------------------------------------
def test_no_run_counts_stored_failed_runs_and_exits_1(tmp_path, monkeypatch, capsys):
    real = run_protocol._execute

    def flaky(spec):
        if spec.seed == 1:
            raise RuntimeError("a plug-in's bug")
        return real(spec)

    monkeypatch.setattr(run_protocol, "_execute", flaky)
    out = tmp_path / "lb"
    args = ["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet", "--seeds",
            "0", "1", "--epochs", "1", "--executor", "local", "--no-figures", "--no-html",
            "--no-progress", "--out", str(out)]
    assert main(args) == 1
    monkeypatch.setattr(run_protocol, "_execute", real)
    capsys.readouterr()
    assert main([*args, "--no-run"]) == 1
    assert "pendulum__reflexnet__T10__seed1" in capsys.readouterr().err
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["protocol"]["runs_failed"] == 1 and board["rows"][0]["n_failed"] == 1
    assert "partial" not in board["protocol"]  # a failed run is a run of the board


def test_rescore_replaces_the_board_and_its_sub_boards_in_one_transaction(
        budget_board, tmp_path, monkeypatch):
    from kcpo_gym.leaderboard import rescore
    from kcpo_gym.leaderboard.schema import METRICS_VERSION

    out = Path(shutil.copytree(budget_board, tmp_path / "b"))
    sub_run = out / "budget" / "K2" / "runs" / "pendulum__reflexnet__T10__seed0.json"
    stale = json.loads(sub_run.read_text())
    stale["metrics_version"] = METRICS_VERSION - 1  # scored by an older definition
    sub_run.write_text(json.dumps(stale))
    # a malformed main run: nothing is written, the sub-board included
    main_run = out / "runs" / "pendulum__reflexnet__T10__seed0.json"
    good = main_run.read_text()
    main_run.write_text("{")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="not valid JSON"):
        rescore.rescore(out, figures=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    main_run.write_text(good)
    board = rescore.rescore(out, figures=False)
    assert set(board.sub_boards) == {"budget/K2"}
    assert json.loads(sub_run.read_text())["metrics_version"] == METRICS_VERSION
    sub = json.loads((out / "budget" / "K2" / "leaderboard.json").read_text())
    assert sub["protocol"]["rescored"] is True and sub["protocol"]["metrics_version"] == \
        METRICS_VERSION
    assert not list(out.rglob("*.tmp"))


def test_a_partial_board_rescores(tmp_path):
    from kcpo_gym.leaderboard import rescore

    out = tmp_path / "lb"
    leaderboard.run(policies=["reflexnet"], out_dir=out, **ONE, **QUIET)
    # the sweep grows to seeds 0 and 1: the board of the stored run is partial
    board = leaderboard.run(policies=["reflexnet"], out_dir=out, run_missing=False,
                            **{**ONE, "seeds": [0, 1]}, **QUIET)
    assert board.board["protocol"]["partial"].startswith("1 of 2 runs")
    again = rescore.rescore(out, figures=False, html=False)
    assert len(again.runs) == 1 and again.board["protocol"]["partial"]
    assert again.board["protocol"]["rescored"] is True


# -- the committed dense board is whole on any machine -------------------------------------------
def test_the_dense_board_is_rewritten_from_an_empty_home_reading_no_dataset(
        tmp_path, monkeypatch, capsys):
    home = tmp_path / "home"
    monkeypatch.setenv("KCPO_GYM_HOME", str(home))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    out = Path(shutil.copytree(DENSE, tmp_path / "dense"))
    assert main(["leaderboard", "run", "--preset", "mpc-dense", "--no-run", "--no-figures",
                 "--no-progress", "--out", str(out)]) == 0
    capsys.readouterr()
    for board in ("", "budget/K10/", "budget/K30/"):
        for name in ("leaderboard.md", "leaderboard.csv", "leaderboard.json",
                     "leaderboard.html"):
            assert (out / board / name).read_bytes() == (DENSE / board / name).read_bytes(), \
                board + name
    assert not (home / "datasets").exists()  # nothing was fetched or generated
    assert main(["leaderboard", "rescore", "--no-figures", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "re-scored 160 runs" in printed and "48 in budget/K10/" in printed
    for board in ("", "budget/K10/", "budget/K30/"):
        assert json.loads((out / board / "leaderboard.json").read_text())["protocol"]["rescored"]
    assert not (home / "datasets").exists()


def test_a_baseline_recovers_an_interrupted_rescore_first(budget_board, tmp_path, monkeypatch,
                                                          plugin):
    """A rescore killed between two renames leaves a committed journal in the baseline board;
    ``--baseline`` finishes it before it reads the board (sub-boards included)."""
    from kcpo_gym.leaderboard import journal, rescore

    killed = Path(shutil.copytree(budget_board, tmp_path / "killed"))
    real, calls = journal.commit, []

    def killed_after_one(tmp, target):
        calls.append(target)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process dies between two renames
        return real(tmp, target)

    monkeypatch.setattr(journal, "commit", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        rescore.rescore(killed, figures=False, html=False)
    monkeypatch.setattr(journal, "commit", real)
    assert (killed / journal.JOURNAL_NAME).is_file()
    board = leaderboard.run(policies=["affine"], out_dir=tmp_path / "mine", baseline=killed,
                            **QUIET)
    assert not (killed / journal.JOURNAL_NAME).exists() and not list(killed.rglob("*.tmp"))
    for sub in ("", "budget/K2/"):
        assert json.loads((killed / sub / "leaderboard.json").read_text())["protocol"][
            "rescored"] is True
    assert {r["policy"] for r in board.runs} == {"reflexnet", "affine"}


def test_a_sub_board_run_to_do_gets_its_data_first_or_one_line_and_exit_2(
        tmp_path, monkeypatch, capsys):
    """From an empty home with no remote, a resume of the dense board whose budget/K10 lacks a
    run must have that run's dataset first; here it can be neither fetched nor generated: one
    line naming the id and the three ways, exit 2, and the run is not attempted."""
    import kcpo_gym.data as kd

    def generator(dataset_id, path, **kwargs):
        raise kd.GeneratorUnavailableError("no expert on this machine")

    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    out = Path(shutil.copytree(DENSE, tmp_path / "dense"))
    (out / "budget" / "K10" / "runs" / "pendulum__kcpo__T10__seed0.json").unlink()
    previous = kd.set_generator(generator)
    try:
        code = main(["leaderboard", "run", "--preset", "mpc-dense", "--no-figures", "--no-html",
                     "--no-progress", "--out", str(out)])
    finally:
        kd.set_generator(previous)
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()  # the resume's warnings, then one error
    errors = [line for line in lines if line.startswith("kcpo-gym: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in "".join(lines)
    assert "dataset 'pendulum/mpc-H40-T10-v1' cannot be had here" in errors[0]
    assert "from the Hub" in errors[0]
    assert not (out / "budget" / "K10" / "runs" / "pendulum__kcpo__T10__seed0.json").exists()
