"""Wall time of the main job (``kcpo-gym demo``, what ``make demo`` runs once the venv is built)
and the time to its first table, and the time to score one new policy against a published board
with ``--baseline``.

    .venv/bin/python benchmarks/main_job.py    # the demo; --baseline on a smoke board and on
                                               # leaderboards/paper-T10 (--skip-paper: not it)

Targets on 2 cores: the demo <= 120 s with its first table within 15 s; ``--baseline``: the cost
of the new policy's runs alone (the baseline's runs are reused, none retrained). The new policy
is a plug-in (a linear map from the state to the plan, installed for the run through
PYTHONPATH), so the figure is the protocol's own cost: 10 seeds x 250 epochs x 4 envs against
the paper board.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import machine, write_results  # benchmarks/ is the script's dir

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from plugin_support import install_affine_plugin  # noqa: E402  (the one plug-in source)

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "kcpo_gym.cli"]
def demo(out: Path) -> dict:
    """``kcpo-gym demo``: total seconds and seconds to the first table line on stdout."""
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "MPLBACKEND": "Agg"}
    start = time.perf_counter()
    proc = subprocess.Popen([*CLI, "demo", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    first = None
    lines = 0
    assert proc.stdout is not None
    for line in proc.stdout:
        lines += 1
        if first is None and line.startswith("---"):  # the rule under a table's header
            first = time.perf_counter() - start
    code = proc.wait()
    if code != 0:
        raise SystemExit(f"kcpo-gym demo exited {code}")
    return {"seconds": time.perf_counter() - start, "first_table_s": first, "lines": lines}


def plugin_site(tmp: Path) -> Path:
    """The ``affine`` plug-in of the tests, installed under ``tmp/site``."""
    return install_affine_plugin(tmp / "site")


def baseline(board: Path, out: Path, site: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(site), "MPLBACKEND": "Agg"}
    start = time.perf_counter()
    subprocess.run([*CLI, "leaderboard", "run", "--policies", "affine", "--baseline", str(board),
                    "--no-progress", "--out", str(out)], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    import json

    proto = json.loads((out / "leaderboard.json").read_text())["protocol"]
    return {"seconds": time.perf_counter() - start, "runs": proto["runs"],
            "runs_reused": proto["runs_reused"], "epochs": proto["epochs"],
            "seeds": len(proto["seeds"])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--skip-paper", action="store_true", help="skip the 250-epoch baseline run")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="kcpo-gym-bench-main-") as tmp:
        tmp = Path(tmp)
        d = demo(tmp / "demo")
        rows.append({"what": "kcpo-gym demo (make demo, venv built)", **d, "target_s": 120.0})
        site = plugin_site(tmp)
        smoke = tmp / "smoke"
        subprocess.run([*CLI, "leaderboard", "run", "--preset", "smoke", "--no-progress",
                        "--no-figures", "--no-html", "--out", str(smoke)], check=True,
                       stdout=subprocess.DEVNULL, env={**os.environ, "MPLBACKEND": "Agg"})
        rows.append({"what": "--baseline <a smoke board> (2 epochs)",
                     **baseline(smoke, tmp / "mine-smoke", site)})
        if not args.skip_paper:
            rows.append({"what": "--baseline leaderboards/paper-T10 (250 epochs)",
                         **baseline(ROOT / "leaderboards" / "paper-T10", tmp / "mine-paper",
                                    site)})
    info = machine()
    lines = ["# main job and --baseline benchmark", "",
             f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']}; the "
             "process executor, one worker per core.", "",
             "| what | wall time | detail | target |", "|---|---|---|---|"]
    for r in rows:
        if "first_table_s" in r:
            detail = f"first table after {r['first_table_s']:.1f} s"
            target = "≤ 120 s, first table ≤ 15 s"
        else:
            detail = (f"{r['runs'] - r['runs_reused']} new runs ({r['seeds']} seeds × "
                      f"{r['epochs']} epochs), {r['runs_reused']} reused")
            target = "the new runs alone"
        lines.append(f"| {r['what']} | {r['seconds']:.0f} s | {detail} | {target} |")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    print(f"recorded in {write_results('main_job', {'rows': rows}, text)}")


if __name__ == "__main__":
    main()
