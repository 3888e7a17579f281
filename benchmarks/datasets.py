"""Expert-dataset generation time (the four default datasets) and closed-loop expert latency.

    .venv/bin/python benchmarks/datasets.py [--horizons 10 20]

Target: the four default T=10 datasets in <= 60 s on 2 cores. The expert's latency is the median
time of one receding-horizon step of ``ExpertPolicy.act`` (one system, warm-started) over
closed-loop episodes.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import torch
from common import machine, write_results  # benchmarks/ is the script's dir

import kcpo_gym  # noqa: F401
from kcpo_gym.data import open_dataset
from kcpo_gym.data.schema import dataset_file_name
from kcpo_gym.envs import system
from kcpo_gym.experts import dataset_id_for, generate_dataset
from kcpo_gym.policies import ExpertPolicy

ANALYTIC = ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
            "KCPO/DifferentialDrive-v0")

TARGET_S = 60.0


def act_latency(env_id: str, episodes: int = 3, steps: int = 100) -> tuple[float, float]:
    """(median, 95th percentile) seconds of one ExpertPolicy.act() in closed loop."""
    expert = ExpertPolicy(env_id)
    env = gym.make(env_id, max_episode_steps=steps)
    times = []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed, options={"u_bounds": system(env_id).bounds_ood}
                           if seed % 2 else None)
        expert.reset()
        done = False
        while not done:
            t = time.perf_counter()
            a = expert.act(obs)
            times.append(time.perf_counter() - t)
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
    times.sort()
    return statistics.median(times), times[int(0.95 * (len(times) - 1))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--horizons", type=int, nargs="+", default=[10])
    args = p.parse_args()
    rows, totals = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for T in args.horizons:
            total = 0.0
            for env_id in ANALYTIC:
                did = dataset_id_for(env_id, T)
                t = time.perf_counter()
                path = generate_dataset(did, Path(tmp) / dataset_file_name(did), progress=False)
                took = time.perf_counter() - t
                total += took
                with open_dataset(path) as ds:
                    s = ds.summary()
                row = {"dataset": did, "seconds": took, "size_bytes": path.stat().st_size,
                       "converged_fraction": min(v["converged_fraction"] for v in s.values()),
                       "mean_iterations": s["train"]["mean_iterations"]}
                if T == 10:
                    row["act_median_ms"], row["act_p95_ms"] = (1e3 * v for v in
                                                               act_latency(env_id))
                rows.append(row)
            totals[T] = total
    info = machine()
    lines = ["# datasets benchmark", "",
             f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
             f"({torch.get_num_threads()} threads).", "",
             "| dataset | generation s | size KiB | min converged | mean iterations (train) | "
             "act() median ms | act() p95 ms |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        act = (f"{r['act_median_ms']:.2f} | {r['act_p95_ms']:.2f}" if "act_median_ms" in r
               else "- | -")
        lines.append(f"| {r['dataset']} | {r['seconds']:.2f} | {r['size_bytes'] / 1024:.0f} | "
                     f"{r['converged_fraction']:.3f} | {r['mean_iterations']:.1f} | {act} |")
    lines.append("")
    for T, total in totals.items():
        lines.append(f"All four T={T} datasets: {total:.1f} s (target {TARGET_S:.0f} s: "
                     f"{TARGET_S / total:.1f}× inside it).")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    print(f"recorded in {write_results('datasets', {'rows': rows, 'totals_s': totals}, text)}")


if __name__ == "__main__":
    main()
