"""The engine envs' Box-DDP expert: one warm receding-horizon step, the one solver against the
retired torch Box-DDP (the anchor, ``torch_anchor.oracle``), in the same run.

    .venv/bin/python benchmarks/engine_expert_step.py [--steps 15] [--note "loaded machine"]

Per engine env (MuJoCo reacher, pymunk cart-pole; the shipped boxddp-T10 sets' T as H): batch 1,
one torch and one numba thread, the median over ``--steps`` closed-loop steps (each warm-started
from the previous plan shifted; the first step, cold, is not timed), both solvers planning from
the same states. Prints the step times, their ratio, the iterations and the largest relative
difference of the plans' costs; records ``results/engine_expert_step.{json,md}``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numba
import numpy as np
import torch

ENVS = ("KCPO/ReacherMujoco-v0", "KCPO/CartpoleSwingUpPymunk-v0")
HORIZON = 10  # the shipped boxddp-T10 sets' T (the engine envs have no mpc sets)


def measure(env_id: str, steps: int) -> dict:
    import torch_anchor  # benchmarks/ is the script's dir

    from kcpo_gym.envs import system
    from kcpo_gym.experts import BoxDDPExpert

    s = system(env_id)
    expert = BoxDDPExpert(env_id, horizon=HORIZON)
    x0 = s.sample_initial_states(1, np.random.default_rng(0))
    x, goal = x0 if isinstance(x0, tuple) else (x0, None)
    lo, hi = s.bounds_in_dist
    expert.plan(x, lo, hi, goal)  # compiles / warms both
    with torch_anchor.oracle():
        expert.plan(x, lo, hi, goal)
    warm = None
    ours, anchor, iters_ours, iters_anchor, dcost = [], [], [], [], []
    for t in range(steps + 1):
        t0 = time.perf_counter()
        a = expert.plan(x, lo, hi, goal, u_init=warm)
        d_ours = time.perf_counter() - t0
        with torch_anchor.oracle():
            t0 = time.perf_counter()
            b = expert.plan(x, lo, hi, goal, u_init=warm)
            d_anchor = time.perf_counter() - t0
        if t:
            ours.append(d_ours)
            anchor.append(d_anchor)
            iters_ours.append(int(a.iterations[0]))
            iters_anchor.append(int(b.iterations[0]))
            dcost.append(abs(float(a.cost[0] - b.cost[0])) / max(1.0, abs(float(b.cost[0]))))
        u = a.u.numpy()
        x = np.asarray(s.dynamics(x, u[:, 0]), np.float64)
        warm = np.concatenate([u[:, 1:], u[:, -1:]], axis=1)
    return {"env_id": env_id, "horizon": HORIZON, "steps": steps,
            "ms": 1e3 * statistics.median(ours), "torch_ms": 1e3 * statistics.median(anchor),
            "iterations": statistics.median(iters_ours),
            "torch_iterations": statistics.median(iters_anchor),
            "max_rel_cost_diff": max(dcost)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--note", default="", help="recorded with the results (e.g. 'loaded machine')")
    args = ap.parse_args()
    from common import write_results

    torch.set_num_threads(1)
    numba.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)
    rows = [measure(env_id, args.steps) for env_id in ENVS]
    lines = ["# The engine envs' Box-DDP expert: one solver vs the retired torch Box-DDP", "",
             args.note, "", "| env | H | one solver ms | torch ms | torch / one | iterations "
             "(one / torch) | max rel. cost diff |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['env_id']} | {r['horizon']} | {r['ms']:.2f} | {r['torch_ms']:.2f} | "
                     f"{r['torch_ms'] / r['ms']:.2f}x | {r['iterations']} / "
                     f"{r['torch_iterations']} | {r['max_rel_cost_diff']:.1e} |")
        print(lines[-1])
    write_results("engine_expert_step", {"note": args.note, "rows": rows},
                  "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
