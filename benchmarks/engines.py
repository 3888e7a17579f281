"""The physics-engine variants against their analytic twins, in the same run: single-env
``step()`` time, the batched engine dynamics and Jacobians, and the expert dataset generation by
the default protocol (1000 train + 100 val + 100 test plans with the in-dist box, val/test again
with the OOD box, horizon 10, seed 0).

    .venv/bin/python benchmarks/engines.py [--steps 5000] [--skip-datasets]

Targets: an engine variant's step() at most 30x its analytic twin's; each engine dataset
generated in at most 5 min on 2 cores.
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np
import torch
from common import machine, median_time, write_results  # benchmarks/ is the script's dir

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import system
from kcpo_gym.experts.generation import generate_splits

TWINS = {"KCPO/ReacherMujoco-v0": "KCPO/Reacher-v0",
         "KCPO/CartpoleSwingUpPymunk-v0": "KCPO/CartpoleSwingUp-v0"}
STEP_RATIO_TARGET = 30.0
DATASET_SECONDS_TARGET = 300.0


def step_time(env_id: str, steps: int) -> float:
    """Median seconds per ``step()`` of the unwrapped env under actions inside the box."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() * 0.5 for _ in range(64)]

    def run():
        env.reset(seed=0)
        for i in range(steps):
            env.step(actions[i & 63])
            if env._needs_reset:
                env.reset()

    return median_time(run, repeats=5) / steps


def batch_rates(env_id: str, B: int = 1000) -> dict[str, float]:
    """Rows per second of ``system.dynamics`` and ``system.jacobians`` on a batch of B."""
    env_system = system(env_id)
    drawn = env_system.sample_initial_states(B, 0)
    x = drawn[0] if env_system.goal_conditioned else drawn
    lo, hi = env_system.bounds_in_dist
    u = np.random.default_rng(0).uniform(lo, hi, size=(B, env_system.n_ctrl))
    return {"dynamics_rows_per_s": B / median_time(lambda: env_system.dynamics(x, u), repeats=5),
            "jacobians_rows_per_s": B / median_time(lambda: env_system.jacobians(x, u),
                                                    repeats=3)}


def dataset_run(env_id: str) -> dict:
    """Generate the default-protocol T=10 splits (nothing written) and summarise them."""
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # unconverged plans are counted below
        splits = generate_splits(env_id, horizon=10, seed=0, progress=False)
    seconds = time.perf_counter() - t
    summary = {}
    for name, s in splits.items():
        lo, hi, u = s["u_lower"][:, None, :], s["u_upper"][:, None, :], s["u"]
        at_bound = (u <= lo + 1e-6) | (u >= hi - 1e-6)
        summary[name] = {"converged_fraction": float(s["converged"].mean()),
                         "mean_iterations": float(s["iterations"].mean()),
                         "at_bound_fraction": float(at_bound.mean())}
    return {"seconds": seconds, "splits": summary,
            "min_converged": min(v["converged_fraction"] for v in summary.values())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--skip-datasets", action="store_true")
    args = p.parse_args()

    rows = []
    for engine_id, twin_id in TWINS.items():
        engine_s, twin_s = step_time(engine_id, args.steps), step_time(twin_id, args.steps)
        row = {"env": engine_id, "twin": twin_id, "step_us": engine_s * 1e6,
               "twin_step_us": twin_s * 1e6, "step_ratio": engine_s / twin_s,
               **batch_rates(engine_id),
               "twin_dynamics_rows_per_s": batch_rates(twin_id)["dynamics_rows_per_s"]}
        if not args.skip_datasets:
            row["dataset"] = dataset_run(engine_id)
            row["twin_dataset_seconds"] = dataset_run(twin_id)["seconds"]
        rows.append(row)

    info = machine()
    lines = [
        "# engines benchmark", "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
        f"({info['torch_threads']} threads), numpy {info['numpy']}.", "",
        "| env | step µs | analytic twin step µs | ratio (target ≤ 30×) | dynamics rows/s "
        "(B=1000) | twin rows/s | jacobians rows/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['env']} | {r['step_us']:.1f} | {r['twin_step_us']:.2f} | "
                     f"{r['step_ratio']:.1f}× | {r['dynamics_rows_per_s']:.3g} | "
                     f"{r['twin_dynamics_rows_per_s']:.3g} | {r['jacobians_rows_per_s']:.3g} |")
    if not args.skip_datasets:
        lines += ["", "Expert datasets, default protocol (T=10, seed 0, 1400 plans; nothing "
                  "written):", "",
                  "| env | generation s (target ≤ 300) | analytic twin s | min converged | "
                  "mean iterations (train) | at bound: test (in-dist) | test_ood |",
                  "|---|---|---|---|---|---|---|"]
        for r in rows:
            d = r["dataset"]
            lines.append(
                f"| {r['env']} | {d['seconds']:.1f} | {r['twin_dataset_seconds']:.1f} | "
                f"{d['min_converged']:.3f} | {d['splits']['train']['mean_iterations']:.1f} | "
                f"{d['splits']['test']['at_bound_fraction']:.1%} | "
                f"{d['splits']['test_ood']['at_bound_fraction']:.1%} |")
    met = all(r["step_ratio"] <= STEP_RATIO_TARGET for r in rows) and all(
        r["dataset"]["seconds"] <= DATASET_SECONDS_TARGET for r in rows if "dataset" in r)
    lines += ["", f"All targets met: {'yes' if met else 'NO'}.", ""]
    text = "\n".join(lines)
    print(text)
    path = write_results("engines", {"targets": {"step_ratio_max": STEP_RATIO_TARGET,
                                                 "dataset_seconds_max": DATASET_SECONDS_TARGET},
                                     "torch_threads": torch.get_num_threads(), "rows": rows},
                         text)
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
