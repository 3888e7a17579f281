"""Outputs never destroy input, and the board's commands refuse what they cannot do: ``--baseline``
never replaces a run of another identity, ``show --html --out`` never writes over a file of the
board (a trailing ``/`` is a directory), ``rescore`` validates every run first, recomputes every
derived metric and replaces the board as a whole, a family without data at the asked horizon is
refused before any work, runs whose data cannot be had are one line naming the three ways, and
``show`` validates what it prints."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard
from kcpo_gym.cli import main
from kcpo_gym.leaderboard import journal, protocol, rescore
from kcpo_gym.leaderboard.references import references

TRACKS = ("imitation", "closed_loop")
RUN0 = "pendulum__reflexnet__T10__seed0"


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    """A finished board: reflexnet on pendulum, seeds 0 and 1, 1 epoch, with checkpoints."""
    out = tmp_path_factory.mktemp("board")
    leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0, 1], epochs=1,
                    executor="local", out_dir=out, progress=False, figures=False, html=False,
                    tracks=TRACKS)
    return out


def _copy(board, tmp_path, name="copy"):
    return Path(shutil.copytree(board, tmp_path / name))


def _snapshot(root):
    """Every file under ``root``: {relative path: bytes}."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# -- --baseline never replaces another run ------------------------------------------------------
def test_baseline_never_replaces_a_run_of_another_identity(board, tmp_path, capsys):
    mine = tmp_path / "mine"  # the user's board: reflexnet with hidden_dim 16
    leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0], epochs=1,
                    executor="local", out_dir=mine, progress=False, figures=False, html=False,
                    tracks=("imitation",), config={"reflexnet": {"hidden_dim": 16}})
    before = _snapshot(mine)
    assert main(["leaderboard", "run", "--baseline", str(board), "--policies", "riccatinet",
                 "--executor", "local", "--no-progress", "--out", str(mine)]) == 2
    err = _one_line(capsys)
    assert f"{RUN0}.json" in err and "config" in err and "never replaced" in err
    assert _snapshot(mine) == before  # nothing written: not the run, not its checkpoint
    assert json.loads((mine / "runs" / f"{RUN0}.json").read_text())["config"]["hidden_dim"] == 16


def test_baseline_keeps_the_same_run_finished_here(board, tmp_path):
    out = _copy(board, tmp_path)  # the same runs, trained here, with their checkpoints
    before = _snapshot(out)
    result = leaderboard.run(policies=["reflexnet"], baseline=board, executor="local",
                             out_dir=out, progress=False, figures=False, html=False)
    assert result.board["protocol"]["runs_reused"] == 2
    for name in (f"runs/{RUN0}.json", f"checkpoints/{RUN0}.safetensors"):
        assert (out / name).read_bytes() == before[name]


# -- show --html --out never writes over the board ----------------------------------------------
@pytest.mark.parametrize("target", ["leaderboard.json", "leaderboard.csv", "leaderboard.md",
                                    f"runs/{RUN0}.json", f"checkpoints/{RUN0}.safetensors",
                                    "figures/page.png", "runs/page.html", "runs"])
def test_show_html_refuses_a_file_of_the_board(board, tmp_path, capsys, target):
    out = _copy(board, tmp_path)
    before = _snapshot(out)
    assert main(["leaderboard", "show", str(out), "--html", "--out", str(out / target)]) == 2
    err = _one_line(capsys)
    assert "a file of the board" in err
    assert _snapshot(out) == before


def test_show_html_out_a_directory_writes_the_page_inside(board, tmp_path, capsys):
    out = _copy(board, tmp_path)
    pages = tmp_path / "pages"
    assert main(["leaderboard", "show", str(out), "--html", "--out", f"{pages}/"]) == 0
    assert (pages / "leaderboard.html").is_file() and not (tmp_path / "pages.html").exists()
    assert capsys.readouterr().out.strip() == str(pages / "leaderboard.html")
    there = tmp_path / "there"
    there.mkdir()  # an existing directory, no slash
    assert main(["leaderboard", "show", str(out), "--html", "--out", str(there)]) == 0
    assert (there / "leaderboard.html").is_file()
    for own in (f"{out}/", str(out / "leaderboard.html")):  # the board's own page
        (out / "leaderboard.html").unlink(missing_ok=True)
        assert main(["leaderboard", "show", str(out), "--html", "--out", own]) == 0
        assert (out / "leaderboard.html").read_text().lstrip().lower().startswith("<!doctype")


# -- rescore --------------------------------------------------------------------------------------
def test_rescore_recomputes_every_derived_metric(board, tmp_path, capsys):
    out = _copy(board, tmp_path)
    for seed in (0, 1):  # stale scores and vs_expert, as after a definition change
        path = out / "runs" / f"pendulum__reflexnet__T10__seed{seed}.json"
        run = json.loads(path.read_text())
        run["metrics"].update({"closed_loop_score_test": -5.0, "closed_loop_score_ood": 7.0,
                               "closed_loop_vs_expert_test": 123.0,
                               "closed_loop_vs_expert_ood": None})
        path.write_text(json.dumps(run))
    stale = json.loads((out / "leaderboard.json").read_text())
    stale["rows"][0]["metrics"]["closed_loop_vs_expert_test"].update({"mean": 0.0, "n": 7})
    (out / "leaderboard.json").write_text(json.dumps(stale))
    assert main(["leaderboard", "rescore", str(out), "--no-figures"]) == 0
    assert "re-scored 2 runs" in capsys.readouterr().out
    refs = references("pendulum/boxddp-T10-v0")["boxes"]
    values: dict[str, list[float]] = {}
    for seed in (0, 1):
        m = json.loads((out / "runs" / f"pendulum__reflexnet__T10__seed{seed}.json"
                        ).read_text())["metrics"]
        for box, tag in (("test", "test"), ("test_ood", "ood")):
            J, e = m[f"closed_loop_cost_{tag}"], refs[box]
            J0 = min(e["J"]["random"], e["J"]["zero"])
            assert m[f"closed_loop_score_{tag}"] == pytest.approx(
                100 * (J0 - J) / (J0 - e["J_ref"]), rel=1e-12)
            assert m[f"closed_loop_vs_expert_{tag}"] == pytest.approx(J / e["J"]["expert"],
                                                                      rel=1e-12)
            for k in (f"closed_loop_score_{tag}", f"closed_loop_vs_expert_{tag}"):
                values.setdefault(k, []).append(m[k])
    row = json.loads((out / "leaderboard.json").read_text())["rows"][0]["metrics"]
    for k, v in values.items():
        assert row[k]["mean"] == pytest.approx(float(np.mean(v)), rel=1e-12)
        assert (row[k]["n"], row[k]["n_null"]) == (2, 0)


@pytest.mark.parametrize("spoil, field", [
    (lambda run: run.pop("metrics"), "metrics"),
    (lambda run: run.update(metrics="x"), "metrics"),
    (lambda run: run["metrics"].update(closed_loop_cost_test="abc"), "closed_loop_cost_test"),
    (lambda run: run.update(env_id="nope"), "nope"),
    (lambda run: run.update(seed=5), "seed5"),
    (lambda run: run.update(curves=None), "curves"),
    (None, "not valid JSON"),
])
def test_rescore_of_a_malformed_run_is_one_line_and_rewrites_nothing(board, tmp_path, capsys,
                                                                     spoil, field):
    out = _copy(board, tmp_path)
    path = out / "runs" / "pendulum__reflexnet__T10__seed1.json"
    if spoil is None:
        path.write_text('{"format": "kcpo-gym-run", ')
    else:
        run = json.loads(path.read_text())
        spoil(run)
        path.write_text(json.dumps(run))
    before = _snapshot(out)
    assert main(["leaderboard", "rescore", str(out), "--no-figures"]) == 2
    err = _one_line(capsys)
    assert path.name in err and field in err
    assert _snapshot(out) == before


def test_a_rescore_that_fails_midway_leaves_the_old_board(board, tmp_path, monkeypatch):
    out = _copy(board, tmp_path)
    path = out / "runs" / f"{RUN0}.json"
    run = json.loads(path.read_text())
    run["metrics"]["closed_loop_vs_expert_test"] = 123.0
    path.write_text(json.dumps(run))
    before = _snapshot(out)
    real, calls = journal._stage, []

    def disk_full(tmp, data):
        calls.append(tmp)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real(tmp, data)

    monkeypatch.setattr(journal, "_stage", disk_full)
    with pytest.raises(OSError, match="No space"):
        rescore.rescore(out, figures=False)
    assert len(calls) == 3
    assert _snapshot(out) == before  # no file replaced, no temporary or journal left


def test_a_rescore_killed_while_renaming_is_rolled_forward(board, tmp_path, monkeypatch):
    clean, killed = _copy(board, tmp_path, "clean"), _copy(board, tmp_path, "killed")
    rescore.rescore(clean, figures=False, html=False)
    real, calls = journal.commit, []

    def killed_after_one(tmp, target):
        calls.append(target)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process dies between two renames
        return real(tmp, target)

    monkeypatch.setattr(journal, "commit", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        rescore.rescore(killed, figures=False, html=False)
    assert (killed / journal.JOURNAL_NAME).is_file()
    monkeypatch.setattr(journal, "commit", real)
    # the next command in that directory finishes the committed replacement first
    leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0, 1], epochs=1,
                    executor="local", out_dir=killed, progress=False, figures=False,
                    html=False, tracks=TRACKS)
    assert not (killed / journal.JOURNAL_NAME).exists()
    assert not [p for p in killed.rglob("*.tmp")]
    for name in (f"runs/{RUN0}.json", "runs/pendulum__reflexnet__T10__seed1.json"):
        assert (killed / name).read_bytes() == (clean / name).read_bytes()


# -- errors where the work cannot be done -------------------------------------------------------
def test_a_family_without_data_at_the_horizon_is_refused_before_any_work(tmp_path, capsys,
                                                                          monkeypatch):
    def never(*_a, **_k):
        raise AssertionError("a run started")

    monkeypatch.setattr(protocol, "_execute", never)
    out = tmp_path / "lb"
    assert main(["leaderboard", "run", "--data", "mpc", "--horizon", "20", "--executor",
                 "local", "--no-progress", "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert "horizon 20" in err and "mpc" in err and "T=10" in err
    assert not out.exists()


def test_runs_whose_data_cannot_be_had_are_one_line_naming_the_three_ways_and_exit_2(
        tmp_path, monkeypatch, capsys):
    """The T=20 sets do not ship and no remote is set; the sweep would generate one on first
    use, but here its generator cannot run: one line naming the id and the three ways to get
    it, exit 2, before any run (no run file, no board)."""
    import kcpo_gym.data as kd
    from kcpo_gym.data.registry import GENERATOR_GROUP, _load_entry_point
    from kcpo_gym.data.schema import parse_dataset_id

    def generator(dataset_id, path, **kwargs):
        if dataset_id == "pendulum/boxddp-T20-v0":
            raise kd.GeneratorUnavailableError("no expert on this machine")
        name = parse_dataset_id(dataset_id).expert
        return _load_entry_point(GENERATOR_GROUP, name, "generator")(dataset_id, path, **kwargs)

    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    previous = kd.set_generator(generator)
    out = tmp_path / "lb"
    try:
        code = main(["leaderboard", "run", "--horizon", "20", "--envs", "pendulum",
                     "--policies", "reflexnet", "--seeds", "0", "--epochs", "1", "--executor",
                     "local", "--no-figures", "--no-html", "--no-progress", "--out", str(out)])
    finally:
        kd.set_generator(previous)
    assert code == 2
    err = _one_line(capsys)
    assert "dataset 'pendulum/boxddp-T20-v0' cannot be had here (no expert on this machine)" \
        in err
    assert "from the Hub" in err and "from a remote" in err and "generate it" in err
    assert not (out / "runs").exists() and not (out / "leaderboard.json").exists()


# -- show validates what it prints --------------------------------------------------------------
@pytest.mark.parametrize("spoil, field", [
    (lambda b: b.update(protocol={}), "protocol: missing field(s) envs"),
    (lambda b: b["protocol"].update(envs=["nope"]), "protocol.envs[0]"),
    (lambda b: b["protocol"].update(epochs="many"), "protocol.epochs"),
    (lambda b: b["rows"][0].update(env_id="nope"), "rows[0].env_id"),
    (lambda b: b["rows"][0]["metrics"]["mse_test"].update(ci95=["lo", 1.0]),
     "rows[0].metrics.mse_test.ci95[0]"),
    (lambda b: b["rows"][0]["metrics"]["mse_test"].update(n="2"), "mse_test.n"),
    (lambda b: b["experts"][0].update(success_test="all"), "experts[0].success_test"),
    (lambda b: b["reference"][0].update(mse_test=[1]), "reference[0].mse_test"),
])
@pytest.mark.parametrize("html", [False, True])
def test_show_of_an_invalid_board_names_the_file_and_field(board, tmp_path, capsys, spoil,
                                                           field, html):
    out = _copy(board, tmp_path)
    value = json.loads((out / "leaderboard.json").read_text())
    spoil(value)
    (out / "leaderboard.json").write_text(json.dumps(value))
    assert main(["leaderboard", "show", str(out), *(["--html"] if html else [])]) == 2
    err = _one_line(capsys)
    assert str(out / "leaderboard.json") in err and field in err
    assert not (out / "leaderboard.html").exists()
