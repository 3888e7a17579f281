"""`kcpo-gym envs`, `rollout` and `demo` through the real console entry point."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from kcpo_gym.cli import main
from kcpo_gym.envs import env_ids


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "kcpo_gym.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_envs_lists_all(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for env_id in ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                   "KCPO/DifferentialDrive-v0"):
        assert env_id in out
    assert "(-100, 100)" in out and "(-0.5, 0.5)" in out


def test_rollout_writes_gif(tmp_path):
    out = tmp_path / "cp.gif"
    r = run_cli("rollout", "KCPO/CartpoleSwingUp-v0", "--out", str(out), "--steps", "12")
    assert r.returncode == 0, r.stderr
    assert "return" in r.stdout and out.exists()
    img = Image.open(out)
    assert img.n_frames == 13 and img.size == (500, 500)


def test_rollout_png_frames_random_policy(tmp_path):
    assert main(["rollout", "reacher", "--out", str(tmp_path / "f.png"), "--policy", "random",
                 "--steps", "3", "--u-bounds", "-0.5", "0.5"]) == 0
    frames = sorted(tmp_path.glob("f_*.png"))
    assert len(frames) == 4
    assert np.asarray(Image.open(frames[0])).shape == (500, 500, 3)


@pytest.mark.parametrize("args, needle", [
    (["rollout", "nope", "--out", "x.gif"], "unknown env_id 'nope'"),
    (["rollout", "pendulum", "--out", "x.mp3"], "--out must end in one of"),
    (["rollout", "pendulum", "--out", "x.gif", "--u-bounds", "1", "-1"], "needs lo < hi"),
    (["rollout", "pendulum", "--out", "x.gif", "--u-bounds", "-9", "1"], "inside the action space"),
    (["rollout", "pendulum", "--out", "x.gif", "--steps", "0"], "--steps must be >= 1"),
])
def test_user_errors_one_line_exit_2(tmp_path, args, needle):
    r = subprocess.run([sys.executable, "-m", "kcpo_gym.cli", *args], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "%|" not in ln]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_argparse_errors_exit_2():
    r = run_cli("rollout")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    r = run_cli("--help")
    assert r.returncode == 0 and "rollout" in r.stdout


def test_demo_scores_the_zoo_beside_the_published_board(tmp_path, capsys):
    """The main job: the env tour, the shipped zoo on every track (no training) and the zoo
    beside the published paper board, in a terminal's width."""
    assert main(["demo", "--out", str(tmp_path), "--episodes", "1", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    n_envs = len(env_ids())
    tour = out[out.index("1. Env tour"):out.index("2. The shipped zoo")]
    assert tour.count(" controller ") == 2 * n_envs and tour.count(" random ") == 2 * n_envs
    assert len(list(tmp_path.glob("*-controller.gif"))) == n_envs
    board = json.loads((tmp_path / "leaderboard.json").read_text())
    assert len(board["rows"]) == 16 and board["protocol"]["runs"] == 16
    runs = [json.loads(p.read_text()) for p in (tmp_path / "runs").glob("*.json")]
    assert {r["source"] for r in runs} == {"zoo"} and {r["epochs"] for r in runs} == {250}
    assert all("train_s" not in r["metrics"] and "closed_loop_score_ood" in r["metrics"]
               for r in runs)
    assert (tmp_path / "leaderboard.html").is_file() and (tmp_path / "figures").is_dir()
    part3 = out[out.index("3. The zoo beside the published board"):]
    assert part3.count(" zoo seed 0 ") == 16 and part3.count(" board mean ") == 16
    assert max(len(line) for line in out.splitlines() if str(tmp_path) not in line) <= 120
    assert "kcpo-gym leaderboard run --preset quick" in out.splitlines()[-1]


def test_rollout_renders_any_policy(tmp_path):
    """A zoo name, a checkpoint file and the expert all render; MP4 through the video extra."""
    from kcpo_gym import policies

    ckpt = policies.make("reflexnet", "pendulum").save(tmp_path / "rf.safetensors")
    for policy, out in (("kcpo", "kcpo.mp4"), (str(ckpt), "ckpt.gif"), ("expert", "e.png")):
        assert main(["rollout", "pendulum", "--policy", policy, "--steps", "4",
                     "--out", str(tmp_path / out)]) == 0
    assert (tmp_path / "kcpo.mp4").stat().st_size > 1000
    assert Image.open(tmp_path / "ckpt.gif").n_frames == 5
    assert len(list(tmp_path.glob("e_*.png"))) == 5
    import imageio.v2 as imageio

    with imageio.get_reader(tmp_path / "kcpo.mp4") as reader:
        assert reader.get_data(0).shape == (500, 500, 3)
