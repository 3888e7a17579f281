"""The README's traced claims about the dense board, one subcommand per claim: each retrains
what it needs (the board commits no checkpoints) with the board's own protocol and traces the
closed loop or the plans.

    .venv/bin/python benchmarks/traced.py pendulum-ood [--seed 0]
    .venv/bin/python benchmarks/traced.py near-goal [--seed 0]
    .venv/bin/python benchmarks/traced.py near-top [--seeds 0 1]

Training is the dense board's (``leaderboards/mpc-T10-v1``): ``policies.make`` and
``policies.fit`` with the ``mpc-dense`` preset's epochs and minibatch, one torch thread, on
the ``mpc-dense`` data (``data.load``: a local copy, a remote, else it names what to fetch).
A retrain is not the board's run bit for bit (training is chaotic in the last float32 bit, see
the docs' "Platform and reproducibility"), so every claim also prints the retrained run's
closed-loop success beside the committed run's. Each subcommand appends its section to
``benchmarks/results/traced.md`` (with the machine) and writes ``traced_<claim>.json``.

- ``pendulum-ood``: ReflexNet, KCPO and the data's MPC on pendulum under the OOD box, from the
  test episodes' starts: the share of the first 10 steps' controls at a bound of the box, the
  median over episodes of the closest |E| to the upright's energy (E = ½ θ̇² − 1.5 g/l (1 −
  cos θ), 0 at upright rest), the episodes that end more than 1.4 rad from upright, and the
  failed episodes.
- ``near-goal``: every policy on the differential drive: the first control's relative error
  ‖u₀ − u₀*‖ / ‖u₀*‖ against the MPC's label on the test states, split into the states where
  the label's first control binds the box (some component at a bound) and where it does not,
  with the count and the median distance to the goal of each; then in closed loop (in-dist box,
  test starts) the median final distance to the goal and the final control's size relative to
  the box's half-width.
- ``near-top``: RiccatiNet and ReflexNet on cart-pole, per seed: in closed loop (in-dist box)
  the share of episodes that reach the top (|θ| < 0.3 rad at some step) and that end in
  success; on the test states within 0.3 rad of upright, the first-control MSE against the
  MPC's label, and the overall MSE.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from common import RESULTS, machine  # benchmarks/ is the script's dir

ROOT = Path(__file__).resolve().parents[1]
BOARD = ROOT / "leaderboards" / "mpc-T10-v1"
#: What to train and where, per claim: (env id, policies).
CLAIMS = {
    "pendulum-ood": ("KCPO/Pendulum-v0", ("reflexnet", "kcpo")),
    "near-goal": ("KCPO/DifferentialDrive-v1", ("kcpo", "reflexnet", "riccatinet", "rnn")),
    "near-top": ("KCPO/CartpoleSwingUp-v0", ("riccatinet", "reflexnet")),
}
#: The pendulum's swing: |θ| beyond this from upright at the end is "still swinging".
SWINGING_RAD = 1.4
#: The cart-pole's top: |θ| under this is "at the top".
TOP_RAD = 0.3


def _dataset_id(env_id: str) -> str:
    from kcpo_gym.data.registry import family_dataset_id

    return family_dataset_id(env_id, 10, "mpc-dense")


#: Epochs of every retrain (None: the preset's; ``--epochs`` sets it, e.g. 1 to check the
#: script end to end; such a run is no trace of the board).
EPOCHS: int | None = None


def _train(name: str, env_id: str, seed: int) -> tuple[object, float]:
    """One policy trained as the dense board trains it: ``(policy, train seconds)``."""
    import torch

    from kcpo_gym import policies
    from kcpo_gym.data import load
    from kcpo_gym.leaderboard import PRESETS

    torch.set_num_threads(1)
    preset = PRESETS["mpc-dense"]
    policy = policies.make(name, env_id, horizon=10, seed=seed)
    start = time.perf_counter()
    epochs = preset["epochs"] if EPOCHS is None else EPOCHS
    policies.fit(policy, load(_dataset_id(env_id)), epochs=epochs, seed=seed,
                 batch_size=preset["batch_size"], progress=False)
    return policy, time.perf_counter() - start


def _committed_success(env_id: str, name: str, seed: int, tag: str) -> float | None:
    """The committed board's run's closed-loop success (``tag``: ``test`` or ``ood``)."""
    from kcpo_gym.data.registry import family_dataset_id

    short = family_dataset_id(env_id, 10, "mpc-dense").split("/")[0]
    path = BOARD / "runs" / f"{short}__{name}__T10__seed{seed}.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text())["metrics"].get(f"success_{tag}")


def _rollout(policy: object, env_id: str, split: dict) -> tuple[object, tuple]:
    """The closed loop from the split's episode starts under their boxes (the board's runner):
    ``(RolloutResult, (x0, u_lower, u_upper, goal))``."""
    from kcpo_gym.envs import canonical_env_id, system
    from kcpo_gym.envs.rollout import rollout
    from kcpo_gym.leaderboard.metrics import episode_starts

    x0, lo, hi, goal = episode_starts(split)
    result = rollout(system(canonical_env_id(env_id)), policy, x0, (lo, hi), None, goal)
    return result, (x0, lo, hi, goal)


def _success(env_id: str, result: object, goal: np.ndarray | None) -> np.ndarray:
    from kcpo_gym.envs import canonical_env_id, system
    from kcpo_gym.leaderboard.references import success

    g = np.broadcast_to(np.asarray(system(canonical_env_id(env_id)).goal_values, np.float64),
                        result.final_state.shape) if goal is None else goal
    return success(env_id, result.final_state, g)


def _goals(env_id: str, goal: np.ndarray | None, n: int) -> np.ndarray:
    """``[n, n_state]`` goals: ``goal``, else the env's default goal for every row."""
    from kcpo_gym.envs import canonical_env_id, system

    if goal is not None:
        return goal
    values = np.asarray(system(canonical_env_id(env_id)).goal_values, np.float64)
    return np.broadcast_to(values, (n, values.size))


def _at_bound(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``[B, S, m]`` controls at a bound of their box ``[B, m]`` (to 1e-6 of its width)."""
    tol = 1e-6 * (hi - lo)[:, None, :]
    return (np.abs(u - lo[:, None, :]) <= tol) | (np.abs(u - hi[:, None, :]) <= tol)


def pendulum_ood(seed: int) -> dict:
    from kcpo_gym.data import load
    from kcpo_gym.envs.pendulum import LENGTH, G
    from kcpo_gym.leaderboard.references import expert_policy

    env_id, names = CLAIMS["pendulum-ood"]
    ds = load(_dataset_id(env_id))
    out: dict = {"env_id": env_id, "seed": seed, "dataset_id": ds.dataset_id, "rows": []}
    controllers = [(n, *_train(n, env_id, seed)) for n in names]
    controllers.append(("mpc", expert_policy(ds), None))
    for name, policy, train_s in controllers:
        r, (x0, lo, hi, goal) = _rollout(policy, env_id, ds["test_ood"])
        cos_th, thdot = r.x[..., 0], r.x[..., 2]
        energy = 0.5 * thdot ** 2 - 1.5 * G / LENGTH * (1.0 - cos_th)
        theta_end = np.abs(np.arctan2(r.final_state[:, 1], r.final_state[:, 0]))
        ok = _success(env_id, r, goal)
        out["rows"].append({
            "policy": name, "train_s": train_s, "episodes": int(len(x0)),
            "at_bound_first10": float(_at_bound(r.u[:, :10], lo, hi).mean()),
            "median_closest_abs_energy": float(np.median(np.nanmin(np.abs(energy), axis=1))),
            "end_swinging": int((theta_end > SWINGING_RAD).sum()),
            "failed": int((~ok).sum()), "success": float(ok.mean()),
            "committed_success_ood": (None if name == "mpc" else
                                      _committed_success(env_id, name, seed, "ood"))})
    return out


def near_goal(seed: int) -> dict:
    import torch

    from kcpo_gym.data import load

    env_id, names = CLAIMS["near-goal"]
    ds = load(_dataset_id(env_id))
    test = ds["test"]
    x = np.asarray(test["x_init"])
    lo, hi = np.asarray(test["u_lower"]), np.asarray(test["u_upper"])
    given = "goal" in test
    goal = _goals(env_id, np.asarray(test["goal"]) if given else None, len(x))
    label = np.asarray(test["u"])[:, 0]  # [N, m] the MPC's first control
    binds = _at_bound(label[:, None], lo, hi)[:, 0].any(axis=-1)
    dist = np.hypot(x[:, 0] - goal[:, 0], x[:, 1] - goal[:, 1])
    out: dict = {"env_id": env_id, "seed": seed, "dataset_id": ds.dataset_id,
                 "states": {"binding": int(binds.sum()), "free": int((~binds).sum()),
                            "median_distance_binding": float(np.median(dist[binds])),
                            "median_distance_free": float(np.median(dist[~binds]))},
                 "rows": []}
    for name in names:
        policy, train_s = _train(name, env_id, seed)
        with torch.no_grad():
            plan = policy.plan(torch.as_tensor(x), torch.as_tensor(lo), torch.as_tensor(hi),
                               torch.as_tensor(goal) if given else None)
        first = np.asarray(plan[:, 0].double().numpy())
        rel = np.linalg.norm(first - label, axis=-1) / np.linalg.norm(label, axis=-1)
        r, (x0, lo0, hi0, goal0) = _rollout(policy, env_id, test)
        goal0 = _goals(env_id, goal0, len(x0))
        end = np.hypot(r.final_state[:, 0] - goal0[:, 0], r.final_state[:, 1] - goal0[:, 1])
        half = (hi0 - lo0) / 2.0
        last = np.abs(r.u[:, -1]) / half
        out["rows"].append({
            "policy": name, "train_s": train_s,
            "median_rel_error_free": float(np.median(rel[~binds])),
            "median_rel_error_binding": float(np.median(rel[binds])),
            "median_final_distance_m": float(np.median(end)),
            "median_final_control_of_half_width": float(np.median(last.max(axis=-1))),
            "success": float(_success(env_id, r, goal0).mean()),
            "committed_success_test": _committed_success(env_id, name, seed, "test")})
    return out


def near_top(seeds: list[int]) -> dict:
    import torch

    from kcpo_gym.data import load

    env_id, names = CLAIMS["near-top"]
    ds = load(_dataset_id(env_id))
    test = ds["test"]
    x = np.asarray(test["x_init"])
    lo, hi = np.asarray(test["u_lower"]), np.asarray(test["u_upper"])
    label = np.asarray(test["u"])
    top = np.abs(np.arctan2(x[:, 3], x[:, 2])) < TOP_RAD
    out: dict = {"env_id": env_id, "seeds": seeds, "dataset_id": ds.dataset_id,
                 "states_near_top": int(top.sum()), "states": int(len(x)), "rows": []}
    for seed in seeds:
        for name in names:
            policy, train_s = _train(name, env_id, seed)
            with torch.no_grad():
                plan = policy.plan(torch.as_tensor(x), torch.as_tensor(lo),
                                   torch.as_tensor(hi), None)
            u = np.asarray(plan.double().numpy())
            r, (_, _, _, goal) = _rollout(policy, env_id, test)
            angle = np.abs(np.arctan2(r.x[..., 3], r.x[..., 2]))
            out["rows"].append({
                "policy": name, "seed": seed, "train_s": train_s,
                "reach_top": float((np.nanmin(angle, axis=1) < TOP_RAD).mean()),
                "success": float(_success(env_id, r, goal).mean()),
                "first_control_mse_near_top": float(np.mean((u[top, 0] - label[top, 0]) ** 2)),
                "mse_test": float(np.mean((u - label) ** 2)),
                "committed_success_test": _committed_success(env_id, name, seed, "test")})
    return out


def _markdown(claim: str, result: dict) -> str:
    m = result["machine"]
    lines = [f"## `{claim}` ({result['recorded']})", "",
             f"`benchmarks/traced.py {claim}` on {m['cpu']}, {m['cores']} cores, torch "
             f"{m['torch']}, one torch thread; data `{result['dataset_id']}`; "
             f"{result['seconds']:.0f} s in all.", ""]
    rows = result["rows"]
    keys = list(rows[0])
    lines += ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(
            "–" if v is None else (f"{v:.4g}" if isinstance(v, float) and math.isfinite(v)
                                   else str(v)) for v in r.values()) + " |")
    extra = {k: v for k, v in result.items()
             if k not in ("rows", "machine", "recorded", "seconds", "dataset_id")}
    lines += ["", f"Run: `{json.dumps(extra)}`.", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    global EPOCHS
    from kcpo_gym.core.files import write_json, write_text

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="claim", required=True)
    for claim in CLAIMS:
        q = sub.add_parser(claim)
        if claim == "near-top":
            q.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
        else:
            q.add_argument("--seed", type=int, default=0)
        q.add_argument("--epochs", type=int, default=None,
                       help="epochs of each retrain (default the mpc-dense preset's)")
        q.add_argument("--out", type=Path, default=RESULTS, help="where the results go")
    args = p.parse_args()
    EPOCHS = args.epochs
    start = time.perf_counter()
    if args.claim == "pendulum-ood":
        result = pendulum_ood(args.seed)
    elif args.claim == "near-goal":
        result = near_goal(args.seed)
    else:
        result = near_top(args.seeds)
    result = {"machine": machine(), "recorded": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                              time.gmtime()),
              "seconds": time.perf_counter() - start, "epochs": EPOCHS or "the preset's",
              **result}
    args.out.mkdir(parents=True, exist_ok=True)
    name = args.claim.replace("-", "_")
    write_json(args.out / f"traced_{name}.json", result)
    md = args.out / "traced.md"
    head = ("# Traced claims\n\nThe README's traced claims about the dense board, each by a "
            "subcommand of `benchmarks/traced.py` (see its docstring); a section per run.\n\n")
    old = md.read_text() if md.is_file() else head
    write_text(md, old + _markdown(args.claim, result))
    print(_markdown(args.claim, result))


if __name__ == "__main__":
    main()
