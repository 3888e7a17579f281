"""What the board says is true: the score's zero, failed runs as results, null seeds counted,
one run identity (resume refuses another run), only our own temporaries removed, the platform
recorded, thread limits in the workers, a Ray address that does not answer, a malformed board,
and re-scoring from stored costs."""

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard
from kcpo_gym.cli import main
from kcpo_gym.data import load
from kcpo_gym.leaderboard import journal, protocol
from kcpo_gym.leaderboard.executors import THREAD_LIMITS, process_pool
from kcpo_gym.leaderboard.metrics import closed_loop
from kcpo_gym.leaderboard.references import closed_loop_score, references
from kcpo_gym.leaderboard.report import aggregate, markdown_table
from kcpo_gym.leaderboard.schema import METRICS_VERSION, read_run
from kcpo_gym.policies import RandomPolicy, ZeroPolicy

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "leaderboards" / "paper-T10"
QUICK = dict(envs=["pendulum"], policies=["reflexnet"], seeds=[0], epochs=1, executor="local",
             progress=False, figures=False, html=False, tracks=("imitation",))


# -- the score's zero ---------------------------------------------------------------------------
@pytest.mark.parametrize("env", ["pendulum", "differential-drive"])
def test_the_zero_action_is_published_and_scores_zero_where_it_is_the_zero(env):
    ds = load(f"{env}/boxddp-T10-v0")
    refs = references(ds.dataset_id)
    for box in ("test", "test_ood"):
        entry = refs["boxes"][box]
        s = ds[box]
        J_zero = float(np.mean(closed_loop(ZeroPolicy(ds.env_id), ds.env_id, s["x_init"],
                                           s["u_lower"], s["u_upper"]).cost))
        assert J_zero == entry["J"]["zero"] == entry["J_zero"]  # recomputed, not read back
        assert entry["J_0"] == min(entry["J"]["random"], entry["J"]["zero"])
        score, reason = closed_loop_score(J_zero, entry)
        if entry["zero_mark"] == "zero":
            assert score == 0.0 and reason is None
        assert closed_loop_score(entry["J_ref"], entry)[0] == pytest.approx(100.0)


def test_doing_nothing_no_longer_scores_near_100_on_the_differential_drive():
    entry = references("differential-drive/boxddp-T10-v0")["boxes"]["test_ood"]
    old = 100 * (entry["J_random"] - entry["J_zero"]) / (entry["J_random"] - entry["J_ref"])
    assert old > 90  # the saturated score of the issue (94.5)
    assert closed_loop_score(entry["J_zero"], entry) == (0.0, None)
    rnd = RandomPolicy("KCPO/DifferentialDrive-v0", seed=0)
    assert rnd.name == "random" and entry["zero_mark"] == "zero"


def test_a_diverged_episode_and_close_marks_give_a_null_score_with_its_reason():
    entry = {"J_0": 100.0, "J_ref": 10.0, "zero_mark": "zero"}
    assert closed_loop_score(float("inf"), entry) == (None, "an episode diverged")
    assert closed_loop_score(None, entry)[0] is None
    score, reason = closed_loop_score(50.0, {"J_0": 100.0, "J_ref": 97.0, "zero_mark": "zero"})
    assert score is None and "under 5%" in reason
    assert closed_loop_score(55.0, entry) == (pytest.approx(50.0), None)


# -- aggregation --------------------------------------------------------------------------------
def _run(seed, score, policy="a", status="ok"):
    return {"env_id": "KCPO/Pendulum-v0", "policy": policy, "horizon": 10, "seed": seed,
            "status": status, "metrics": {} if status == "failed" else
            {"closed_loop_score_test": score, "mse_test": 1.0 + seed}}


def test_null_seeds_are_counted_and_shown_never_hidden():
    runs = [_run(0, 90.0), _run(1, None), _run(2, None), _run(3, None),
            *[_run(k, 50.0 + k, policy="b") for k in range(4)]]
    board = aggregate(runs, {"epochs": 1, "horizon": 10, "seeds": [0, 1, 2, 3], "tracks": []})
    a, b = board["rows"]
    s = a["metrics"]["closed_loop_score_test"]
    assert (s["n"], s["n_null"], s["mean"]) == (1, 3, 90.0)
    assert (b["metrics"]["closed_loop_score_test"]["n"],
            b["metrics"]["closed_loop_score_test"]["n_null"]) == (4, 0)
    md = markdown_table(board)
    line = next(row for row in md.splitlines() if "| a (T=10)" in row)
    assert "**90 [90, 90]** (n=1)" in line  # best on 1 seed, and it says so
    assert "(n=" not in next(row for row in md.splitlines() if "| b (T=10)" in row)


def test_failed_runs_are_counted_per_row():
    runs = [_run(0, 10.0), _run(1, None, status="failed")]
    row = aggregate(runs, {"tracks": []})["rows"][0]
    assert (row["n_seeds"], row["n_failed"], row["failed_seeds"]) == (2, 1, [1])
    assert row["metrics"]["mse_test"]["n_null"] == 1
    assert "2 (1 failed)" in markdown_table(aggregate(runs, {"tracks": []}))


# -- failed runs --------------------------------------------------------------------------------
def test_a_run_that_raises_is_a_result_and_resume_retries_it(tmp_path, monkeypatch, capsys):
    real = protocol._execute

    def flaky(spec):
        if spec.seed == 1:
            raise RuntimeError("a plug-in's bug")
        return real(spec)

    monkeypatch.setattr(protocol, "_execute", flaky)
    out = tmp_path / "lb"
    args = ["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet", "--seeds",
            "0", "1", "--epochs", "1", "--executor", "local", "--no-figures", "--no-html",
            "--no-progress", "--out", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "1 run(s) failed" in err and "pendulum__reflexnet__T10__seed1" in err
    failed = json.loads((out / "runs" / "pendulum__reflexnet__T10__seed1.json").read_text())
    assert failed["status"] == "failed" and "a plug-in's bug" in failed["error"]
    assert failed["checkpoint"] is None
    ok = out / "runs" / "pendulum__reflexnet__T10__seed0.json"
    assert read_run(ok)["status"] == "ok"
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["rows"][0]["n_failed"] == 1 and board["protocol"]["runs_failed"] == 1
    stamp = ok.stat().st_mtime_ns
    monkeypatch.setattr(protocol, "_execute", real)
    assert main(args) == 0  # resume retries the failed run, reuses the good one
    assert read_run(out / "runs" / "pendulum__reflexnet__T10__seed1.json")["status"] == "ok"
    assert ok.stat().st_mtime_ns == stamp


# -- run identity -------------------------------------------------------------------------------
def test_resume_refuses_a_stored_run_of_another_config(tmp_path, capsys):
    out = tmp_path / "lb"
    first = leaderboard.run(out_dir=out, config={"reflexnet": {"hidden_dim": 16}}, **QUICK)
    run = first.runs[0]
    assert run["config"]["hidden_dim"] == 16 and run["metrics_version"] == METRICS_VERSION
    assert len(run["dataset_sha256"]) == 64
    for key in ("cpu_model", "cpu_count", "torch_threads", "blas", "versions"):
        assert key in run["platform"]
    assert run["platform"]["torch_threads"] == 1
    with pytest.raises(ValueError, match="config: the run has .*'hidden_dim': 16"):
        leaderboard.run(out_dir=out, config={"reflexnet": {"hidden_dim": 64}}, **QUICK)
    # the default config (hidden_dim 256) is another run too; through the CLI: one line, exit 2
    assert main(["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet",
                 "--seeds", "0", "--epochs", "1", "--executor", "local", "--no-progress",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config" in err
    again = leaderboard.run(out_dir=out, config={"reflexnet": {"hidden_dim": 16}}, **QUICK)
    assert again.board["protocol"]["runs_reused"] == 1


def test_resume_refuses_another_dataset_file(tmp_path):
    out = tmp_path / "lb"
    leaderboard.run(out_dir=out, **QUICK)
    path = out / "runs" / "pendulum__reflexnet__T10__seed0.json"
    run = json.loads(path.read_text())
    run["dataset_sha256"] = "0" * 64
    path.write_text(json.dumps(run))
    with pytest.raises(ValueError, match="dataset_sha256"):
        leaderboard.run(out_dir=out, **QUICK)


# -- files --------------------------------------------------------------------------------------
def test_a_sweep_removes_only_the_temporaries_it_created(tmp_path):
    out = tmp_path / "lb"
    (out / "runs").mkdir(parents=True)
    mine = [out / ".draft.tmp.md", out / "runs" / ".notes.tmp", out / ".x.json.123.tmp"]
    for p in mine:
        p.write_text("the user's")
    leftover = out / "runs" / ".pendulum__reflexnet__T10__seed0.json.999-abc.tmp"
    leftover.write_text("half written by a killed sweep")
    (out / ".leaderboard-temporaries").write_text(f"{leftover}\n")
    leaderboard.run(out_dir=out, **QUICK)
    assert all(p.read_text() == "the user's" for p in mine)
    assert not leftover.exists() and not (out / ".leaderboard-temporaries").exists()


def test_a_listed_name_outside_the_board_is_never_removed(tmp_path):
    out = tmp_path / "lb"
    (out / "runs").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (out / "link").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    outside = [tmp_path / "x.tmp", tmp_path / "elsewhere" / "y.tmp"]
    for p in outside:
        p.write_text("not the board's")
    leftover = out / "runs" / ".a.json.1-ab.tmp"
    leftover.write_text("half written")
    listed = [f"{out}/../x.tmp", f"{out}/runs/../../x.tmp", f"{out}/link/y.tmp", str(leftover)]
    (out / ".leaderboard-temporaries").write_text("\n".join(listed) + "\n")
    leaderboard.TemporaryNames(out / ".leaderboard-temporaries").remove_leftovers()
    assert all(p.read_text() == "not the board's" for p in outside)
    assert not leftover.exists() and not (out / ".leaderboard-temporaries").exists()
    # a re-scoring's journal the same: neither renamed into the board nor removed
    (out / "leaderboard.json").write_text("old")
    (out / journal.JOURNAL_NAME).write_text(
        f"{out}/../x.tmp\t{out}/leaderboard.json\n{out}/link/y.tmp\t{out}/runs/a.json\ncommit\n")
    assert journal.recover(out) is True
    assert all(p.read_text() == "not the board's" for p in outside)
    assert (out / "leaderboard.json").read_text() == "old" and not (out / "runs/a.json").exists()


def _interrupted_rescore(out: Path, monkeypatch, committed: bool) -> tuple[dict, dict]:
    """The paper board's ``leaderboard.json`` in ``out``, and a re-scoring of it killed before
    its first rename (``committed``: after its journal was marked committed, else while staging
    its second file); returns (the old board, the new one)."""
    out.mkdir()
    old = json.loads((PAPER / "leaderboard.json").read_text())
    (out / "leaderboard.json").write_text(json.dumps(old))
    new = json.loads(json.dumps(old))
    new["rows"][0]["metrics"]["mse_test"]["mean"] = 0.0512345
    files = {"leaderboard.json": json.dumps(new).encode(), "leaderboard.md": b"new table\n"}

    def killed(*args):
        raise KeyboardInterrupt  # the process dies here, leaving what it wrote

    real_stage, staged = journal._stage, []

    def stage_then_die(tmp, data):
        if staged and not committed:
            killed()
        staged.append(tmp)
        real_stage(tmp, data)

    monkeypatch.setattr(journal, "_stage", stage_then_die)
    monkeypatch.setattr(journal, "commit", killed)
    # a kill runs no cleanup: the journal and its temporaries stay as they were at that instant
    monkeypatch.setattr(Path, "unlink", lambda self, missing_ok=False: None)
    with pytest.raises(KeyboardInterrupt):
        journal.replace_all(out, files)
    monkeypatch.undo()
    assert (out / journal.JOURNAL_NAME).is_file() and staged
    assert json.loads((out / "leaderboard.json").read_text()) == old
    return old, new


@pytest.mark.parametrize("committed", [True, False])
def test_show_finishes_or_undoes_an_interrupted_rescore_first(tmp_path, monkeypatch, capsys,
                                                             committed):
    out = tmp_path / "lb"
    old, new = _interrupted_rescore(out, monkeypatch, committed)
    want = markdown_table(new if committed else old)
    assert markdown_table(new) != markdown_table(old)
    assert leaderboard.show(out) == want
    assert not (out / journal.JOURNAL_NAME).exists() and not list(out.glob("*.tmp"))
    assert json.loads((out / "leaderboard.json").read_text()) == (new if committed else old)
    # the command line the same, and --html writes the page of that one board
    cli_out = tmp_path / "cli"
    _interrupted_rescore(cli_out, monkeypatch, committed)
    assert main(["leaderboard", "show", str(cli_out)]) == 0
    assert capsys.readouterr().out.strip() == want.strip()
    assert not (cli_out / journal.JOURNAL_NAME).exists() and not list(cli_out.glob("*.tmp"))


def test_show_html_finishes_an_interrupted_rescore_first(tmp_path, monkeypatch, capsys):
    out = tmp_path / "lb"
    _, new = _interrupted_rescore(out, monkeypatch, committed=True)
    assert main(["leaderboard", "show", str(out), "--html"]) == 0
    assert not (out / journal.JOURNAL_NAME).exists()
    assert json.loads((out / "leaderboard.json").read_text()) == new
    page = (out / "leaderboard.html").read_text()
    assert "0.0512" in page and "0.0536" not in page, "the page is not of the new board"


def test_show_of_a_malformed_board_is_one_line_and_exit_2(tmp_path, capsys):
    for text in ("{", json.dumps({"format": "kcpo-gym-leaderboard", "format_version": 1,
                                  "protocol": {}, "rows": [{"env_id": "x"}]}),
                 json.dumps({"format": "kcpo-gym-leaderboard", "format_version": 1,
                             "protocol": {}, "rows": [{"env_id": "KCPO/Pendulum-v0",
                                                       "policy": "p", "horizon": 10,
                                                       "n_seeds": 1,
                                                       "metrics": {"mse_test": 3}}]})):
        (tmp_path / "leaderboard.json").write_text(text)
        assert main(["leaderboard", "show", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err


# -- executors ----------------------------------------------------------------------------------
def _environment():
    import torch

    return {k: os.environ.get(k) for k in THREAD_LIMITS}, torch.get_num_threads()


def test_process_workers_see_the_thread_limits(monkeypatch):
    for k in THREAD_LIMITS:
        monkeypatch.setenv(k, "7")
    with process_pool(1) as pool:
        seen, torch_threads = pool.submit(_environment).result()
    assert seen == THREAD_LIMITS and torch_threads == 1
    assert all(os.environ[k] == "7" for k in THREAD_LIMITS)  # the driver's are restored


def test_an_unreachable_ray_address_fails_fast_with_one_line(capsys):
    import socket

    with socket.socket() as s:  # a port that nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    code = main(["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet",
                 "--seeds", "0", "--epochs", "1", "--executor", "ray", "--address",
                 f"127.0.0.1:{port}", "--no-progress", "--out", "/tmp/kcpo-gym-ray-probe"])
    elapsed = time.monotonic() - start
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "does not answer" in err
    assert elapsed < 120  # a bound on a hang (the issue saw > 4 minutes), not a timing target
    shutil.rmtree("/tmp/kcpo-gym-ray-probe", ignore_errors=True)


# -- re-scoring ---------------------------------------------------------------------------------
def test_the_committed_paper_board_is_scored_by_the_current_definition():
    board = json.loads((PAPER / "leaderboard.json").read_text())
    assert board["protocol"]["metrics_version"] == METRICS_VERSION
    checked = 0
    for path in sorted((PAPER / "runs").glob("*.json"))[::9]:
        run = read_run(path)
        assert run is not None and run["metrics_version"] == METRICS_VERSION
        refs = references(run["dataset_id"])
        for box, tag in (("test", "test"), ("test_ood", "ood")):
            e = refs["boxes"][box]
            J = run["metrics"][f"closed_loop_cost_{tag}"]
            expected = 100 * (min(e["J"]["random"], e["J"]["zero"]) - J) / (
                min(e["J"]["random"], e["J"]["zero"]) - e["J_ref"])
            assert run["metrics"][f"closed_loop_score_{tag}"] == pytest.approx(expected,
                                                                               rel=1e-12)
            checked += 1
    assert checked >= 30


@pytest.mark.parametrize("argv", [
    ["leaderboard", "run", "--preset", "smoke", "--out", "/proc/kcpo-gym/x"],
    ["demo", "--out", "/proc/kcpo-gym/x"],
    ["datasets", "generate", "pendulum/boxddp-T10-v0", "--publish", "/proc/kcpo-gym/x"],
])
def test_every_out_path_is_probed_before_any_work(argv, monkeypatch, capsys):
    import kcpo_gym.data.registry as registry
    import kcpo_gym.demo as demo

    def never(*_a, **_k):
        raise AssertionError("work started before the output path was probed")

    monkeypatch.setattr(registry, "generate", never)
    monkeypatch.setattr(demo, "run_demo", never)
    monkeypatch.setattr(protocol, "_execute", never)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "/proc/kcpo-gym/x" in err


# -- platform -----------------------------------------------------------------------------------
_EPYC = """processor	: 0
vendor_id	: AuthenticAMD
cpu family	: 23
model		: 49
model name	: AMD EPYC 7B12
stepping	: 0
flags		: fpu sse sse2 sse4_1 sse4_2 smep fma avx avx2 avx512f avx512bw amx_tile bmi2

processor	: 1
vendor_id	: GenuineIntel
"""
_ARM = """processor	: 0
Features	: fp asimd evtstrm aes asimdhp sve sve2 cpuid
CPU implementer	: 0x41
CPU architecture: 8
CPU variant	: 0x1
CPU part	: 0xd0c
"""


def test_the_platform_record_names_the_cpu_kernels_and_blas():
    import torch

    from kcpo_gym.core.platform import _parse_cpuinfo, platform_info

    epyc = _parse_cpuinfo(_EPYC)
    assert (epyc["cpu_vendor"], epyc["cpu_family"], epyc["cpu_model_number"],
            epyc["cpu_stepping"], epyc["cpu_model"]) == ("AuthenticAMD", "23", "49", "0",
                                                         "AMD EPYC 7B12")
    assert epyc["cpu_flags"] == ["amx_tile", "avx", "avx2", "avx512bw", "avx512f", "fma",
                                 "sse4_1", "sse4_2"]  # not smep, sse2 or the second CPU's
    arm = _parse_cpuinfo(_ARM)
    assert (arm["cpu_vendor"], arm["cpu_model_number"], arm["cpu_flags"]) == (
        "0x41", "0xd0c", ["asimd", "asimdhp", "sve", "sve2"])
    info = platform_info()
    for key in ("cpu_vendor", "cpu_family", "cpu_model_number", "cpu_stepping", "cpu_flags"):
        assert key in info
    assert info["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    torch_blas = next(b for b in info["blas"] if b["user"] == "torch")
    assert f"BLAS_INFO={torch_blas['name']}," in torch.__config__.show()  # never []
    assert any(b["user"] == "numpy" and b["name"] for b in info["blas"])


def test_platform_difference_names_the_field_that_decides_floating_point():
    from kcpo_gym.core.platform import platform_difference, platform_info

    here = platform_info()
    assert platform_difference(here, here) is None
    assert platform_difference({**here, "torch_threads": 7, "cpu_count": 64}, here) is None
    assert platform_difference({**here, "cpu_family": "23"}, here).startswith("cpu_family:")
    numba = {**here["versions"], "numba": "0.1"}
    assert "versions" in platform_difference({**here, "versions": numba}, here)
    old = {"cpu_model": here["cpu_model"], "cpu_count": 2, "torch_threads": 1, "blas": []}
    assert platform_difference(old, here) == "cpu_vendor: not recorded"
    assert platform_difference({"recorded": False}, here) == "cpu_vendor: not recorded"


def test_resume_warns_once_when_a_stored_run_was_computed_on_another_platform(tmp_path):
    from kcpo_gym.core.platform import PlatformWarning

    out = tmp_path / "lb"
    leaderboard.run(out_dir=out, **{**QUICK, "seeds": [0, 1]})
    for seed in (0, 1):
        path = out / "runs" / f"pendulum__reflexnet__T10__seed{seed}.json"
        run = json.loads(path.read_text())
        run["platform"]["cpu_family"] = "23"
        path.write_text(json.dumps(run))
    with pytest.warns(PlatformWarning) as seen:
        again = leaderboard.run(out_dir=out, **{**QUICK, "seeds": [0, 1]})
    assert again.board["protocol"]["runs_reused"] == 2  # reused, with the warning
    mine = [w for w in seen if issubclass(w.category, PlatformWarning)]
    assert len(mine) == 1
    text = str(mine[0].message)
    assert "2 of 2 stored run(s)" in text and "cpu_family" in text and "\n" not in text
