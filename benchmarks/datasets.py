"""Expert-dataset generation time (the four default datasets) and closed-loop expert latency;
with ``--mpc``, the receding-horizon (MPC) datasets.

    .venv/bin/python benchmarks/datasets.py [--horizons 10 20]
    .venv/bin/python benchmarks/datasets.py --mpc [--envs pendulum ...] [--publish DIR]
    .venv/bin/python benchmarks/datasets.py --dense [--envs pendulum ...] [--workers 2]

Target: the four default T=10 datasets in <= 60 s on 2 cores. The expert's latency is the median
time of one receding-horizon step of ``ExpertPolicy.act`` (one system, warm-started) over
closed-loop episodes.

``--mpc`` (results in ``results/datasets_mpc.*``): per published ``<env>/mpc-H<H>-T10-v0``
(:func:`kcpo_gym.experts.mpc.mpc_dataset_ids`) the generation time (target <= 10 min per env on
2 cores), the file size, and the noiseless MPC of the file
(``ExpertPolicy.from_dataset_metadata``) in closed loop (:func:`kcpo_gym.envs.rollout`, the env's
float32 observations) on 100 episodes from the train split's starts, under the in-dist and
under the OOD box: success (:func:`kcpo_gym.leaderboard.references.success` on the final state,
100 steps), median steps to reach the goal (the first step whose state part of the cost is
within ``system.success_cost``) and the share of controls at a bound over each episode's first
20 steps. ``--publish DIR`` writes the files into DIR (with ``$SOURCE_DATE_EPOCH`` for the time
stamp) and adds their entries to ``DIR/manifest.json``, the success table in the description.

``--dense`` (results in ``results/datasets_mpc_v1.*``): each published dense
``<env>/mpc-H<H>-T10-v1`` and its OOD-curve set ``<env>/oodcurve-H<H>-T10-v1``, generated the way
a user's first ``load(id, generate=True)`` does (:func:`kcpo_gym.data.registry.generate`, into
the cache's ``generated/``, where the leaderboard then finds them), ``--workers`` processes at
once with one thread each, the envs dealt so that the two workers' loads are even; each file's
sha256 is compared with the manifest's (bit-for-bit reproduction on this CPU).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from common import RESULTS, machine, write_results  # benchmarks/ is the script's dir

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


MPC_TARGET_S = 600.0
AT_BOUND_STEPS = 20


def mpc_closed_loop(metadata: dict, x0: np.ndarray, goal: np.ndarray | None,
                    box: tuple[np.ndarray, np.ndarray]) -> dict:
    """The noiseless MPC of a dataset in closed loop from ``x0 [B, n]`` (goals ``[B, n]``)
    under ``box``: success share, median steps to the goal, share of controls at a bound over
    the first 20 steps, wall seconds."""
    from kcpo_gym.envs import rollout
    from kcpo_gym.leaderboard.references import success

    env_id = metadata["env_id"]
    env_system = system(env_id)
    policy = ExpertPolicy.from_dataset_metadata(metadata)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = rollout(env_id, policy, x0, box, None, goal)
    took = time.perf_counter() - t
    goals = np.broadcast_to(env_system.goal_values, x0.shape) if goal is None else goal
    ok = success(env_id, r.final_state, goals)
    B, S1, n = r.x.shape
    state_cost = env_system.final_cost(r.x.reshape(B * S1, n),
                                       np.repeat(goals, S1, axis=0)).reshape(B, S1)
    reached = state_cost <= env_system.success_cost
    first = np.where(reached.any(axis=1), reached.argmax(axis=1), np.inf)
    lo, hi = (np.asarray(b, np.float64) for b in box)
    u = r.u[:, :AT_BOUND_STEPS]
    at_bound = (np.abs(u - lo) <= 1e-6 * (1 + np.abs(lo))) | \
        (np.abs(u - hi) <= 1e-6 * (1 + np.abs(hi)))
    return {"success": float(ok.mean()), "median_steps_to_goal": float(np.median(first)),
            "at_bound_first20": float(at_bound.mean()), "episodes": B, "seconds": took}


def mpc_description(dataset_id: str, H: int, runs: dict) -> str:
    """The manifest description of a published mpc dataset, with its success table."""
    inn, ood = runs["in_dist"], runs["ood"]
    return (f"Receding-horizon Box-DDP MPC labels, {dataset_id}: closed-loop episodes of the "
            f"H={H} MPC (DART noise 10% of the box width on the executed control, every 10th "
            f"step kept), each label its certified H-step plan. The noiseless MPC (H={H}) on "
            f"{inn['episodes']} episodes from the train starts, 100 steps: success in-dist "
            f"{inn['success']:.0%}, OOD {ood['success']:.0%}; median steps to the goal "
            f"{inn['median_steps_to_goal']:g} / {ood['median_steps_to_goal']:g}; controls at a "
            f"bound over the first 20 steps {inn['at_bound_first20']:.0%} / "
            f"{ood['at_bound_first20']:.0%}.")


def run_mpc(envs: list[str] | None, publish: str | None) -> None:
    """The ``--mpc`` mode (module docstring)."""
    from kcpo_gym.core.files import file_lock
    from kcpo_gym.data.manifest import (
        MANIFEST_FORMAT,
        MANIFEST_VERSION,
        load_manifest,
        make_entry,
        write_manifest,
    )
    from kcpo_gym.experts import mpc

    ids = [i for i in mpc.mpc_dataset_ids()
           if envs is None or i.split("/")[0] in envs]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(publish) if publish else Path(tmp)
        for did in ids:
            env_id, H, T, seed = mpc.resolve_mpc_dataset_id(did)
            path = out_dir / dataset_file_name(did)
            t = time.perf_counter()
            mpc.generate_mpc_dataset(did, path, progress=True)
            took = time.perf_counter() - t
            env_system = system(env_id)
            x0, goal = mpc.split_starts(env_id, seed)["train"]
            with open_dataset(path) as ds:
                meta, summary = ds.metadata, ds.summary()
                counts = dict(ds.counts)
            runs = {"in_dist": mpc_closed_loop(meta, x0, goal, env_system.bounds_in_dist),
                    "ood": mpc_closed_loop(meta, x0, goal, env_system.bounds_ood)}
            row = {"dataset": did, "H": H, "seconds": took, "size_bytes": path.stat().st_size,
                   "samples": counts, "unconverged_plans": meta["unconverged_plans"],
                   "retried_plans": meta["retried_plans"],
                   "converged_fraction": min(v["converged_fraction"] for v in summary.values()),
                   "mean_iterations": summary["train"]["mean_iterations"], "mpc": runs}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if publish:
                stats = {**summary, "mpc_success": {k: v["success"] for k, v in runs.items()},
                         "mpc_closed_loop": runs, "generation_s": took}
                key, entry = make_entry(path, stats=stats,
                                        description=mpc_description(did, H, runs))
                manifest_file = out_dir / "manifest.json"
                with file_lock(manifest_file):
                    data = load_manifest(manifest_file).to_json() if manifest_file.exists() \
                        else {"format": MANIFEST_FORMAT, "manifest_version": MANIFEST_VERSION,
                              "datasets": {}}
                    data["datasets"][key] = entry
                    write_manifest(manifest_file, data)
    # rows of envs not run this time are kept from the last recording
    previous = RESULTS / "datasets_mpc.json"
    if previous.is_file():
        kept = {r["dataset"]: r for r in json.loads(previous.read_text())["rows"]}
        kept.update({r["dataset"]: r for r in rows})
        order = mpc.mpc_dataset_ids()
        rows = sorted(kept.values(), key=lambda r: order.index(r["dataset"])
                      if r["dataset"] in order else len(order))
    info = machine()
    lines = ["# mpc datasets benchmark", "",
             f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
             f"({torch.get_num_threads()} threads).", "",
             "Generation of each `<env>/mpc-H<H>-T10-v0` (target "
             f"{MPC_TARGET_S:.0f} s per env), and its noiseless MPC in closed loop on 100 "
             "episodes (train starts, 100 steps) in-dist / OOD.", "",
             "| dataset | generation s | size KiB | samples | success in / OOD | median steps "
             "to goal in / OOD | at bound, first 20 steps, in / OOD | closed loop s in / OOD |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r["mpc"]["in_dist"], r["mpc"]["ood"]
        lines.append(
            f"| {r['dataset']} | {r['seconds']:.0f} | {r['size_bytes'] / 1024:.0f} | "
            f"{sum(r['samples'].values())} | {a['success']:.0%} / {b['success']:.0%} | "
            f"{a['median_steps_to_goal']:g} / {b['median_steps_to_goal']:g} | "
            f"{a['at_bound_first20']:.0%} / {b['at_bound_first20']:.0%} | "
            f"{a['seconds']:.0f} / {b['seconds']:.0f} |")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    print(f"recorded in {write_results('datasets_mpc', {'rows': rows}, text)}")


#: Busy-machine seconds of the last recording (pendulum, cart-pole, reacher, diff. drive): the
#: order in which the dense sets are dealt to the workers (longest first, each to the lighter).
DENSE_ORDER = ("pendulum", "cartpole-swingup", "differential-drive-v1", "reacher")


def _generate_dense(ids: list[str]) -> list[dict]:
    """Generate ``ids`` one after another in this process (one thread); their rows."""
    torch.set_num_threads(1)
    from kcpo_gym.data import get_entry
    from kcpo_gym.data.registry import check_copy, generate

    rows = []
    for did in ids:
        t = time.perf_counter()
        path = generate(did, progress=False)
        took = time.perf_counter() - t
        with open_dataset(path) as ds:
            meta, counts = ds.metadata, {k: int(v) for k, v in ds.counts.items()}
        entry = get_entry(did)
        problem = check_copy(path, did, entry)
        rows.append({"id": did, "seconds": took, "size": path.stat().st_size, "counts": counts,
                     "unconverged_plans": meta.get("unconverged_plans"),
                     "retried_plans": meta.get("retried_plans"),
                     "matches_manifest": problem is None, "mismatch": problem})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def run_dense(envs: list[str] | None, workers: int) -> None:
    """The ``--dense`` mode (module docstring)."""
    from concurrent.futures import ProcessPoolExecutor

    from kcpo_gym.experts import mpc
    from kcpo_gym.experts.ood_curve import family_ood_curve_id

    ids = [i for i in mpc.mpc_dataset_ids(version=mpc.DENSE_VERSION)
           if envs is None or i.split("/")[0] in envs]
    ids.sort(key=lambda i: DENSE_ORDER.index(i.split("/")[0]) if i.split("/")[0] in DENSE_ORDER
             else len(DENSE_ORDER))
    queues: list[list[str]] = [[] for _ in range(max(1, workers))]
    for k, did in enumerate(ids):  # snake order: longest with shortest
        lane = k % len(queues) if (k // len(queues)) % 2 == 0 else -1 - k % len(queues)
        queues[lane] += [did, family_ood_curve_id(did)]
    start = time.perf_counter()
    with ProcessPoolExecutor(len(queues)) as pool:
        rows = [r for lane in pool.map(_generate_dense, queues) for r in lane]
    wall = time.perf_counter() - start
    info = machine()
    order = {i: k for k, i in enumerate(
        [j for did in mpc.mpc_dataset_ids(version=mpc.DENSE_VERSION)
         for j in (did, family_ood_curve_id(did))])}
    rows.sort(key=lambda r: order.get(r["id"], len(order)))
    lines = ["# Dense (v1) mpc datasets: generation", "",
             f"Machine: {info['cpu']}, {info['cores']} cores; {len(queues)} generations at "
             f"once, one thread each (torch {info['torch']}). Wall time of all: {wall:.0f} s.",
             "",
             "Each file generated as a user's first `load(id, generate=True)` does, into the "
             "cache; `sha256 = manifest` says the file reproduced the published checksum bit for "
             "bit on this CPU.", "",
             "| dataset | samples | size | plans retried cold | generation | sha256 = manifest |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        samples = " / ".join(f"{v:,}" for v in r["counts"].values())
        lines.append(f"| `{r['id']}` | {samples} | {r['size'] / 1e6:.1f} MB | "
                     f"{r['retried_plans']} | {r['seconds']:.0f} s | "
                     f"{'yes' if r['matches_manifest'] else 'no'} |")
    lines += ["", f"Target (SPEC §4b): <= {MPC_TARGET_S:.0f} s per env on 2 cores for the "
              "dense set (the OOD-curve set, generated on first use by the board, is listed "
              "apart):", ""]
    lines += [f"- `{r['id']}`: {r['seconds']:.0f} s "
              f"({'met' if r['seconds'] <= MPC_TARGET_S else 'missed'})"
              for r in rows if "/mpc-" in r["id"]]
    lines.append("")
    text = "\n".join(lines)
    print(text)
    recorded = write_results("datasets_mpc_v1", {"datasets": rows, "wall_s": wall}, text)
    print(f"recorded in {recorded}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--horizons", type=int, nargs="+", default=[10])
    p.add_argument("--mpc", action="store_true", help="the receding-horizon (mpc) datasets")
    p.add_argument("--envs", nargs="+", default=None, help="--mpc: these envs (short names)")
    p.add_argument("--publish", default=None, metavar="DIR",
                   help="--mpc: write the files into DIR and add them to DIR/manifest.json")
    p.add_argument("--dense", action="store_true",
                   help="the dense (v1) mpc datasets and their OOD-curve sets, into the cache")
    p.add_argument("--workers", type=int, default=2, help="--dense: generations at once")
    args = p.parse_args()
    if args.dense:
        run_dense(args.envs, args.workers)
        return
    if args.mpc:
        run_mpc(args.envs, args.publish)
        return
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
