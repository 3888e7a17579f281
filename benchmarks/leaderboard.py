"""Wall time of the leaderboard presets (process executor, all cores), from scratch.

    .venv/bin/python benchmarks/leaderboard.py                      # smoke and quick
    .venv/bin/python benchmarks/leaderboard.py --paper-dir leaderboards/paper-T10
                                                        # also record a finished paper sweep

Targets on 2 cores: smoke <= 60 s, quick <= 5 min, paper <= 60 min. The paper preset takes about
an hour, so it is not rerun here: ``--paper-dir`` reads the wall time the sweep recorded
(``protocol.wall_s`` is written by ``kcpo-gym leaderboard run``) — start it with
``kcpo-gym leaderboard run --preset paper --out leaderboards/paper-T10`` on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from common import machine, write_results  # benchmarks/ is the script's dir

from kcpo_gym import leaderboard

TARGETS_S = {"smoke": 60.0, "quick": 300.0, "paper": 3600.0}


def timed(preset: str) -> float:
    with tempfile.TemporaryDirectory(prefix=f"kcpo-gym-bench-{preset}-") as tmp:
        start = time.perf_counter()
        leaderboard.run(preset=preset, executor="process", out_dir=tmp, progress=False)
        return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["smoke", "quick"])
    p.add_argument("--paper-dir", default=None, help="a finished paper sweep to record")
    args = p.parse_args()
    rows = [{"preset": name, "seconds": timed(name), "target_s": TARGETS_S[name]}
            for name in args.presets]
    if args.paper_dir:
        board = json.loads((Path(args.paper_dir) / "leaderboard.json").read_text())
        rows.append({"preset": "paper", "seconds": board["protocol"]["wall_s"],
                     "target_s": TARGETS_S["paper"], "source": args.paper_dir})
    info = machine()
    lines = ["# leaderboard benchmark", "",
             f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']}; process "
             "executor, one worker per core, one torch thread each.", "",
             "| preset | runs | wall time | target | within |", "|---|---|---|---|---|"]
    runs = {"smoke": "16 × 2 epochs", "quick": "48 × 30 epochs", "paper": "160 × 250 epochs"}
    for r in rows:
        within = "yes" if r["seconds"] <= r["target_s"] else "no"
        lines.append(f"| {r['preset']} | {runs[r['preset']]} | {r['seconds']:.0f} s | "
                     f"{r['target_s']:.0f} s | {within} |")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    print(f"recorded in {write_results('leaderboard', {'rows': rows}, text)}")


if __name__ == "__main__":
    main()
