"""Learning curves of every registered policy on a data family's datasets: how many epochs a
preset needs (the ``mpc`` preset's epochs are chosen from this).

    .venv/bin/python benchmarks/learning_curves.py --data mpc [--epochs 200] [--workers 2]

Per (env, policy), seed 0, the leaderboard's training (``policies.make`` with the default config,
``policies.fit`` with the paper's AdamW settings, one torch thread per worker process): the
validation MSE (``val``, in-dist box) after each epoch. Reported: val MSE at a few epochs, its
best, and the first epoch whose val MSE is within 10% of that best ("plateau"). The preset
takes the largest plateau epoch over all runs, rounded up to a multiple of 25.
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor

from common import machine, write_results  # benchmarks/ is the script's dir

PLATEAU = 0.10
MARKS = (10, 25, 50, 100, 150, 200, 250)


def curve(job: tuple[str, str, str, int]) -> dict:
    """One (env, policy) learning curve (runs in a worker process, one torch thread)."""
    import torch

    torch.set_num_threads(1)
    from kcpo_gym import policies
    from kcpo_gym.data.registry import family_dataset_id

    env_id, name, data, epochs = job
    dataset_id = family_dataset_id(env_id, 10, data)
    policy = policies.make(name, env_id, horizon=10, seed=0)
    start = time.perf_counter()
    history = policies.fit(policy, dataset_id, epochs=epochs, seed=0, progress=False)
    took = time.perf_counter() - start
    val = [h["val_mse"] for h in history]
    best = min(val)
    plateau = next(i + 1 for i, v in enumerate(val) if v <= (1 + PLATEAU) * best)
    return {"env_id": env_id, "policy": name, "dataset_id": dataset_id, "epochs": epochs,
            "val_mse": val, "val_ood_mse": [h["val_ood_mse"] for h in history],
            "best_val_mse": best, "best_epoch": val.index(best) + 1, "plateau_epoch": plateau,
            "seconds": took}


def main() -> None:
    from kcpo_gym import policies
    from kcpo_gym.leaderboard import FAMILY_ENVS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="mpc", choices=sorted(FAMILY_ENVS))
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    jobs = [(e, name, args.data, args.epochs) for e in FAMILY_ENVS[args.data]
            for name in policies.list_policies()]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(curve, jobs))
    wall = time.perf_counter() - start
    marks = [m for m in MARKS if m <= args.epochs]
    chosen = 25 * math.ceil(max(r["plateau_epoch"] for r in rows) / 25)
    info = machine()
    lines = [f"# learning curves, data family `{args.data}`", "",
             f"Machine: {info['cpu']}, {info['cores']} cores, {args.workers} worker processes "
             f"(one torch thread each); {wall:.0f} s wall.", "",
             f"Seed 0, {args.epochs} epochs, val MSE (in-dist box) after the epoch; plateau: the "
             f"first epoch within {PLATEAU:.0%} of the run's best val MSE.", "",
             "| env | policy | " + " | ".join(f"ep {m}" for m in marks)
             + " | best (epoch) | plateau | train s |",
             "|---|---|" + "---|" * len(marks) + "---|---|---|"]
    for r in rows:
        cells = " | ".join(f"{r['val_mse'][m - 1]:.4g}" for m in marks)
        lines.append(f"| {r['env_id']} | {r['policy']} | {cells} | {r['best_val_mse']:.4g} "
                     f"({r['best_epoch']}) | {r['plateau_epoch']} | {r['seconds']:.0f} |")
    lines += ["", f"Largest plateau epoch, rounded up to a multiple of 25: **{chosen}**.", ""]
    text = "\n".join(lines)
    print(text)
    path = write_results(f"learning_curves_{args.data}",
                         {"rows": rows, "chosen_epochs": chosen, "wall_s": wall,
                          "workers": args.workers}, text)
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
