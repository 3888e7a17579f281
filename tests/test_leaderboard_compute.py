"""The board's compute axis against the compiled MPC: ``leaderboard time-expert`` times the
data's MPC on the compiled Box-DDP by the policies' step_ms protocol, records it with the
platform in ``expert_timing.json``, and the board shows it beside the stored step time (table,
page, words) whenever it is written, from the file alone."""

import json
from pathlib import Path

import pytest

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard
from kcpo_gym.cli import main
from kcpo_gym.leaderboard.compute import TIMING_NAME, compiled_expert, read_expert_timing
from kcpo_gym.leaderboard.protocol import Protocol
from kcpo_gym.leaderboard.report import compute_words

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    """ReflexNet on the shipped pendulum mpc set, one seed and epoch, timed."""
    out = tmp_path_factory.mktemp("compute") / "board"
    proto = Protocol(envs=("pendulum",), seeds=(0,), epochs=1, data="mpc",
                     tracks=("imitation", "closed_loop", "timing"), batch_size=250)
    leaderboard.run(proto, ["reflexnet"], out, "local", progress=False, figures=False,
                    html=False)
    return out


def test_time_expert_records_the_compiled_mpc_and_the_board_shows_it(board, capsys):
    assert main(["leaderboard", "time-expert", "--no-figures", str(board)]) == 0
    printed = capsys.readouterr().out
    timing = read_expert_timing(board)
    (entry,) = timing["entries"]
    assert entry["dataset_id"] == "pendulum/mpc-H40-T10-v0" and entry["step_ms"] > 0
    assert timing["platform"]["torch_threads"] == 1 and "compiled" in timing["solver"]
    assert "the data's MPC, compiled" in printed
    written = json.loads((board / "leaderboard.json").read_text())
    (expert,) = written["experts"]
    assert expert["step_ms_compiled"] == entry["step_ms"]  # the file's number, as it is
    assert expert["step_ms"] is not None  # the runs' own timing of today's solver stays
    md = (board / "leaderboard.md").read_text()
    assert "MPC H=40, compiled" in md and "expert_timing.json" in md
    assert "MPC H=40, compiled" in (board / "leaderboard.html").read_text()
    words = compute_words(written)
    assert "on the compiled Box-DDP" in words and "× as long" in words
    # a rewrite from the stored runs keeps it (it reads the file, no dataset)
    again = leaderboard.run(Protocol.from_record(written["protocol"]), ["reflexnet"], board,
                            "local", progress=False, figures=False, html=False,
                            run_missing=False)
    assert again.board["experts"][0]["step_ms_compiled"] == entry["step_ms"]


def test_the_compiled_mpc_is_the_data_s_mpc_on_the_other_solver():
    from kcpo_gym.data import load
    from kcpo_gym.leaderboard.references import expert_policy

    ds = load("pendulum/mpc-H40-T10-v0")
    ours, theirs = compiled_expert(ds), expert_policy(ds)
    assert (ours.horizon, ours.expert.tol, ours.expert.max_iter) == \
        (theirs.horizon, theirs.expert.tol, theirs.expert.max_iter)
    assert ours._compiled and not theirs._compiled
    with pytest.raises(ValueError, match="not a receding-horizon"):
        compiled_expert(load("pendulum/boxddp-T10-v0"))


def test_a_malformed_timing_file_is_named(tmp_path):
    (tmp_path / TIMING_NAME).write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match=TIMING_NAME):
        read_expert_timing(tmp_path)
    assert read_expert_timing(tmp_path / "nowhere") is None


def test_the_dense_board_says_its_compute_against_the_compiled_mpc():
    """The committed dense board carries the compiled MPC's timing, and its words say which
    way the ratio falls (generated: the README's words test checks them byte for byte)."""
    dense = REPO / "leaderboards" / "mpc-T10-v1"
    timing = read_expert_timing(dense)
    assert {e["env_id"] for e in timing["entries"]} == set(
        json.loads((dense / "leaderboard.json").read_text())["protocol"]["envs"])
    board = json.loads((dense / "leaderboard.json").read_text())
    assert all(e.get("step_ms_compiled") for e in board["experts"])
    assert "compiled" in compute_words(board)
