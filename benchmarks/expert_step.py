"""The MPC expert's warm receding-horizon step: today's torch Box-DDP against the compiled one,
certified labels per second, and crocoddyl's C++ ``SolverBoxDDP`` (SPEC §3 "Box-DDP at full
speed", §8 targets).

    .venv/bin/python benchmarks/expert_step.py [--steps 20] [--note "loaded machine"]
    .venv/bin/python benchmarks/expert_step.py --no-crocoddyl      # without the anchor

Parts, all in one run (results in ``results/expert_step.*`` with the machine):

- **Warm step** (batch 1, one thread: ``torch.set_num_threads(1)``, ``numba.set_num_threads(1)``),
  per analytic env at its data's H (:data:`kcpo_gym.experts.mpc.MPC_HORIZONS`): a noiseless
  closed-loop episode of ``--steps`` steps under the in-dist box from the first train start of
  the mpc protocol (:func:`kcpo_gym.experts.mpc.split_starts`), driven by
  :func:`kcpo_gym.experts.label` (the compiled Box-DDP, the family's certificate and retry rule),
  each step warm-started from the previous plan shifted by one step (last control repeated).
  The retired torch solver (the tests' oracle ``tests/torch_box_ddp.py`` in the mpc family's
  planner of its time, :func:`torch_anchor.certified_plans`) is timed on
  the very same (state, warm start) pairs. Medians over the warm steps (t ≥ 1); the JIT compile
  is excluded (one solve before timing); the ratio is today / compiled.
- **Labels per second** (2 threads, then 1): the same closed loop batched over ``--batch``
  episodes (their own train starts), every plan certified, for ``--label-steps`` steps; labels
  per second = episodes · steps / seconds.
- **crocoddyl** (``crocoddyl==3.2.1`` from PyPI in its own venv, ``--croc-python``, default
  ``/work/bench-croc-venv/bin/python``; built with ``python -m venv /work/bench-croc-venv &&
  /work/bench-croc-venv/bin/pip install crocoddyl==3.2.1``), run as a subprocess of this script
  (``--croc-worker``): the same warm closed-loop step (one thread, solve from the shifted previous
  solution, ``maxiter`` 100, its default stopping threshold) on (a) its built-in
  ``ActionModelUnicycle`` at H=20 with the box ±1 on both controls, and (b) our
  differential-drive-v1 at H=20, its in-dist box, as a Python-derived
  ``crocoddyl.ActionModelAbstract`` whose ``calc``/``calcDiff`` run the generated source of
  :mod:`kcpo_gym.envs.compiled` (the env's one definition) in Python: every node costs Python
  calls, so (b) measures crocoddyl's solver plus that overhead, not its C++ speed. The ratio
  ours/crocoddyl compares our differential-drive-v1 step (H=20) with (a) and with (b).

``--recertify`` (results in ``results/expert_step_recertify.*``) instead checks the published
``<env>/mpc-H<H>-T10-v0`` labels and those of the dense ``-v1`` sets (read from the loopback Hub
fixture, ``tests/hub/datasets/kcpo-gym/kcpo-gym-datasets/``, where they are staged) under the
compiled solver (:func:`kcpo_gym.experts.label`):
every label warm-started from its stored ``u_plan`` at its stored state and box, (a) under the
certificate the file records (its ``tol``, ``max_iter``; no decrease test in v0, v1's
``decrease_tol``): how many are
certified as they are (0 iterations) and how far the cost moves; (b) under today's certificate
(with :data:`kcpo_gym.experts.mpc.DECREASE_TOL`): how many pass as they are; and (c) every
episode start (``t == 0``, solved from zeros by the generator) solved again from zeros under
(a): how many plans come back bit for bit, the largest control and relative cost differences.
It also solves every label of the T=10 boxddp sets again from zeros with the file's T-step
certificate (what the T-step expert did) and compares the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

CROC_PYTHON = "/work/bench-croc-venv/bin/python"
TARGET_STEP_MS = 2.0
TARGET_CROC_RATIO = 10.0


# --------------------------------------------------------------------------------------------
# crocoddyl worker (runs in the crocoddyl venv: numpy and crocoddyl only)
# --------------------------------------------------------------------------------------------


def _croc_closed_loop(make_problem, step_x, x0, T, steps, maxiter=100):
    """Warm closed loop on a crocoddyl problem; returns per-step solve seconds, iterations."""
    import crocoddyl

    problem = make_problem(x0)
    problem.nthreads = 1  # its default, 2, spins on a shared machine (0.3 ms -> 500 ms)
    solver = crocoddyl.SolverBoxDDP(problem)
    solver.solve([], [], maxiter)  # cold first step (not timed as a warm step)
    x = step_x(x0, np.array(solver.us[0]))
    times, iters, costs = [], [], []
    for _ in range(steps):
        xs = [np.array(v) for v in solver.xs]
        us = [np.array(v) for v in solver.us]
        xs = xs[1:] + xs[-1:]
        us = us[1:] + us[-1:]
        xs[0] = x.copy()
        problem.x0 = x.copy()
        t = time.perf_counter()
        solver.solve(xs, us, maxiter)
        times.append(time.perf_counter() - t)
        iters.append(int(solver.iter))
        costs.append(float(solver.cost))
        x = step_x(x, np.array(solver.us[0]))
    return times, iters, costs, float(solver.th_stop)


def croc_worker(in_path: str, out_path: str) -> None:
    import math

    import crocoddyl

    spec = json.loads(Path(in_path).read_text())
    steps = spec["steps"]
    out = {"crocoddyl": getattr(crocoddyl, "__version__", "?")}
    # (a) the built-in unicycle at H=20, box ±1
    uni = crocoddyl.ActionModelUnicycle()
    uni.u_lb, uni.u_ub = -np.ones(2), np.ones(2)
    uni_data = uni.createData()

    def uni_problem(x0):
        return crocoddyl.ShootingProblem(x0, [uni] * 20, uni)

    def uni_step(x, u):
        uni.calc(uni_data, x, u)
        return np.array(uni_data.xnext)

    t, it, cost, th = _croc_closed_loop(uni_problem, uni_step, np.array([-1.0, -1.0, 1.0]), 20,
                                        steps)
    out["unicycle"] = {"times": t, "iterations": it, "th_stop": th, "costs": cost}
    # (b) our differential drive (generated source of the env's step_fn), Python action model
    ns = {"math": math}
    exec(spec["source"], ns)
    step, step_jac = ns["step"], ns["step_jac"]
    n, m = spec["n"], spec["m"]
    Cm = np.array(spec["C"])
    cvec = np.array(spec["c"])
    lo, hi = np.array(spec["lo"]), np.array(spec["hi"])

    class DiffDrive(crocoddyl.ActionModelAbstract):
        def __init__(self, terminal):
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(n), m, 1)
            self.terminal = terminal
            self.u_lb, self.u_ub = lo.copy(), hi.copy()

        def calc(self, data, x, u=None):
            x = np.asarray(x)
            if u is None or self.terminal:
                data.cost = float(0.5 * x @ Cm[:n, :n] @ x + cvec[:n] @ x)
                data.xnext = x
                return
            tau = np.concatenate([x, u])
            out = np.empty(n)
            step(x, np.asarray(u), out)
            data.xnext = out
            data.cost = float(0.5 * tau @ Cm @ tau + cvec @ tau)

        def calcDiff(self, data, x, u=None):
            x = np.asarray(x)
            if u is None or self.terminal:
                data.Lx = Cm[:n, :n] @ x + cvec[:n]
                data.Lxx = Cm[:n, :n]
                return
            tau = np.concatenate([x, u])
            out, A, B = np.empty(n), np.empty((n, n)), np.empty((n, m))
            step_jac(x, np.asarray(u), out, A, B)
            g = Cm @ tau + cvec
            data.Fx, data.Fu = A, B
            data.Lx, data.Lu = g[:n], g[n:]
            data.Lxx, data.Luu, data.Lxu = Cm[:n, :n], Cm[n:, n:], Cm[:n, n:]

    running, terminal = DiffDrive(False), DiffDrive(True)
    run_data = running.createData()

    def dd_problem(x0):
        return crocoddyl.ShootingProblem(x0, [running] * spec["H"], terminal)

    def dd_step(x, u):
        running.calc(run_data, x, u)
        return np.array(run_data.xnext)

    t, it, cost, th = _croc_closed_loop(dd_problem, dd_step, np.array(spec["x0"]), spec["H"],
                                        steps)
    out["differential_drive"] = {"times": t, "iterations": it, "th_stop": th}
    Path(out_path).write_text(json.dumps(out))


# --------------------------------------------------------------------------------------------
# ours and today's
# --------------------------------------------------------------------------------------------


def _shift(u: np.ndarray) -> np.ndarray:
    return np.concatenate([u[:, 1:], u[:, -1:]], axis=1)


def warm_steps(env_id: str, H: int, steps: int) -> dict:
    """Our closed loop at batch 1; today's solver timed on the same (state, warm) pairs."""
    from torch_anchor import certified_plans  # benchmarks/ is the script's dir

    from kcpo_gym.envs import system
    from kcpo_gym.experts import label
    from kcpo_gym.experts.mpc import split_starts

    s = system(env_id)
    x0, goal = split_starts(env_id, 0, {"train": 1})["train"]
    lo, hi = (b[None] for b in s.bounds_in_dist)
    label(x0, (lo, hi), goal, env_id=env_id, horizon=H)  # compile outside the timing
    x, warm, records, ours, iters = x0, None, [], [], []
    for t in range(steps + 1):
        t0 = time.perf_counter()
        r = label(x, (lo, hi), goal, env_id=env_id, horizon=H, warm_start=warm)
        dt = time.perf_counter() - t0
        if t >= 1:
            ours.append(dt)
            iters.append(int(r.iterations[0]))
            records.append((x, warm))
        assert r.converged.all()
        x = np.asarray(s.dynamics(x, r.u[:, 0]), np.float64)
        warm = _shift(r.u)
    today, today_iters, dcost = [], [], []
    for x, warm in records:
        t0 = time.perf_counter()
        sol, _ = certified_plans(env_id, H, x, lo, hi, goal, warm)
        today.append(time.perf_counter() - t0)
        today_iters.append(int(sol["iterations"][0]))
        mine = label(x, (lo, hi), goal, env_id=env_id, horizon=H, warm_start=warm)
        dcost.append(abs(float(mine.cost[0] - sol["cost"][0])) / max(1.0, abs(sol["cost"][0])))
    return {"env": env_id, "H": H, "steps": steps,
            "compiled_ms": 1e3 * statistics.median(ours),
            "compiled_p90_ms": 1e3 * float(np.percentile(ours, 90)),
            "today_ms": 1e3 * statistics.median(today),
            "ratio": statistics.median(today) / statistics.median(ours),
            "compiled_iterations_median": statistics.median(iters),
            "today_iterations_median": statistics.median(today_iters),
            "max_rel_cost_diff": max(dcost)}


def label_rate(env_id: str, H: int, batch: int, steps: int, threads: int) -> dict:
    import numba

    from kcpo_gym.envs import system
    from kcpo_gym.experts import label
    from kcpo_gym.experts.mpc import split_starts

    numba.set_num_threads(threads)
    s = system(env_id)
    x, goal = split_starts(env_id, 0, {"train": batch})["train"]
    lo, hi = (np.broadcast_to(b, (batch, s.n_ctrl)) for b in s.bounds_in_dist)
    label(x[:2], (lo[:2], hi[:2]), None if goal is None else goal[:2], env_id=env_id,
          horizon=H)  # compile the threaded kernel outside the timing
    warm, solves, total = None, 0, 0.0
    certified = 0
    for _ in range(steps):
        t0 = time.perf_counter()
        r = label(x, (lo, hi), goal, env_id=env_id, horizon=H, warm_start=warm)
        total += time.perf_counter() - t0
        solves += r.solves
        certified += int(r.converged.sum())
        x = np.asarray(s.dynamics(x, r.u[:, 0]), np.float64)
        warm = _shift(r.u)
    numba.set_num_threads(1)
    return {"env": env_id, "H": H, "threads": threads, "batch": batch, "steps": steps,
            "labels_per_s": batch * steps / total, "certified": certified,
            "labels": batch * steps, "solves": solves}


UNICYCLE_DT = 0.1  # crocoddyl.ActionModelUnicycle's defaults: dt, cost weights (10, 1)
UNICYCLE_WEIGHTS = (10.0, 1.0)


def unicycle_step(xp, x, u):
    """crocoddyl's ``ActionModelUnicycle`` dynamics (the anchor's model, for the like-for-like
    comparison), against the array API like an env's ``step_fn``."""
    px, py, th = xp.unstack(x, axis=-1)
    v, w = xp.unstack(u, axis=-1)
    return xp.stack([px + xp.cos(th) * v * UNICYCLE_DT, py + xp.sin(th) * v * UNICYCLE_DT,
                     th + w * UNICYCLE_DT], axis=-1)


def ours_on_unicycle(steps: int) -> dict:
    """Our compiled Box-DDP on crocoddyl's unicycle problem (H=20, box ±1, cost ½‖10x‖² +
    ½‖u‖², terminal ½‖10x‖², x0 = (−1, −1, 1)), the mpc family's certificate, warm closed
    loop; :func:`kcpo_gym.control.compiled_ddp.solve_arrays` directly (no ``label`` checks)."""
    import dataclasses

    import torch

    from kcpo_gym.control.compiled_ddp import solve_arrays
    from kcpo_gym.control.lq import prepare_cost
    from kcpo_gym.envs import system
    from kcpo_gym.envs.compiled import compile_system
    from kcpo_gym.experts.mpc import _DEFAULT_SETTINGS, DECREASE_TOL

    base = system("differential-drive")
    dyn = compile_system(dataclasses.replace(base, env_id="crocoddyl/Unicycle",
                                             step_fn=unicycle_step))
    H, n, m = 20, 3, 2
    wx, wu = UNICYCLE_WEIGHTS
    C = np.diag([wx**2] * n + [wu**2] * m)[None, None]
    Cm = prepare_cost(torch.from_numpy(C), n).numpy()
    c = np.zeros((1, 1, n + m))
    Cf, cf = np.ascontiguousarray(C[0, :, :n, :n]), np.zeros((1, n))
    lo, hi = -np.ones((1, H, m)), np.ones((1, H, m))
    tol, max_iter = _DEFAULT_SETTINGS

    def solve(x, u):
        return solve_arrays(dyn, x, u, C, Cm, c, Cf, cf, lo, hi, max_iter, tol, DECREASE_TOL)

    x = np.array([[-1.0, -1.0, 1.0]])
    r = solve(x, np.zeros((1, H, m)))
    times, iters, costs = [], [], []
    for _ in range(steps):
        x = r["x"][:, 1]
        warm = _shift(r["u"])
        t = time.perf_counter()
        r = solve(x, warm)
        times.append(time.perf_counter() - t)
        iters.append(int(r["iterations"][0]))
        costs.append(float(r["cost"][0]))
        assert r["converged"].all()
    return {"ms": 1e3 * statistics.median(times), "iterations_median": statistics.median(iters),
            "costs": costs}


def run_crocoddyl(python: str, steps: int, ours_dd: dict) -> dict | None:
    from kcpo_gym.envs import system
    from kcpo_gym.envs.compiled import compiled_dynamics
    from kcpo_gym.experts.mpc import split_starts

    if not Path(python).exists():
        print(f"crocoddyl: {python} not found (see the module docstring); skipped")
        return None
    env_id = "KCPO/DifferentialDrive-v1"
    s = system(env_id)
    C, c = s.quadratic_cost_terms()
    x0, _ = split_starts(env_id, 0, {"train": 1})["train"]
    lo, hi = s.bounds_in_dist
    spec = {"steps": steps, "source": compiled_dynamics(env_id).source, "n": s.n_state,
            "m": s.n_ctrl, "C": C.tolist(), "c": c.tolist(), "lo": lo.tolist(),
            "hi": hi.tolist(), "H": 20, "x0": x0[0].tolist()}
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp, "in.json"), Path(tmp, "out.json")
        src.write_text(json.dumps(spec))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run([python, __file__, "--croc-worker", str(src), str(dst)], check=True,
                       env=env)
        res = json.loads(dst.read_text())
    out = {"version": res["crocoddyl"]}
    for key in ("unicycle", "differential_drive"):
        t = res[key]["times"]
        out[key] = {"ms": 1e3 * statistics.median(t),
                    "iterations_median": statistics.median(res[key]["iterations"]),
                    "th_stop": res[key]["th_stop"]}
    ours = ours_dd["compiled_ms"]
    uni = ours_on_unicycle(steps)
    out["ours_unicycle"] = {"ms": uni["ms"], "iterations_median": uni["iterations_median"]}
    cc = np.array(res["unicycle"]["costs"])
    out["unicycle_max_rel_cost_diff"] = float(np.max(np.abs(np.array(uni["costs"]) - cc)
                                                     / np.maximum(1.0, np.abs(cc))))
    out["ratio_unicycle_like_for_like"] = uni["ms"] / out["unicycle"]["ms"]
    out["ratio_ours_to_unicycle"] = ours / out["unicycle"]["ms"]
    out["ratio_ours_to_python_model"] = ours / out["differential_drive"]["ms"]
    return out


#: The loopback Hub's dataset repo folder (the staged published files that do not ship).
HUB_FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "hub" / "datasets" / "kcpo-gym" / \
    "kcpo-gym-datasets"


def recertify() -> dict:
    """The ``--recertify`` check (module docstring) on the shipped mpc v0 sets and the dense
    v1 sets of the Hub fixture."""
    import kcpo_gym.data as kd
    from kcpo_gym.core.files import sha256_file
    from kcpo_gym.experts import label
    from kcpo_gym.experts.mpc import DENSE_VERSION, mpc_dataset_ids

    out = []
    sources = [(did, None) for did in mpc_dataset_ids()] + [
        (did, HUB_FIXTURE / kd.get_entry(did).hub.path)
        for did in mpc_dataset_ids(version=DENSE_VERSION)]
    for did, path in sources:
        ds = kd.load(did) if path is None else kd.open_dataset(path)
        if path is not None and kd.get_entry(did).sha256 != sha256_file(path):
            raise RuntimeError(f"{path}: not the published bytes of {did}")
        p = ds.metadata["expert"]["parameters"]
        H = int(p["horizon"])
        row = {"id": did, "labels": 0, "v0_as_is": 0, "v0_certified": 0, "now_as_is": 0,
               "now_certified": 0, "v0_max_rel_cost": 0.0, "now_max_rel_drop": 0.0,
               "starts": 0, "starts_bitwise": 0, "starts_max_du": 0.0,
               "starts_max_rel_cost": 0.0, "starts_same_iterations": 0}
        t0 = time.perf_counter()
        for split in ("train", "val", "test", "val_ood", "test_ood"):
            s = ds[split]
            x, lo, hi, up, J = (s[k][:] for k in ("x_init", "u_lower", "u_upper", "u_plan",
                                                 "cost"))
            goal = s["goal"][:] if "goal" in s else None
            scale = np.maximum(1.0, np.abs(J))
            a = label(x, (lo, hi), goal, env_id=ds.env_id, horizon=H, warm_start=up,
                      tol=p["tol"], max_iter=p["max_iter"],
                      decrease_tol=p.get("decrease_tol", 0.0))
            b = label(x, (lo, hi), goal, env_id=ds.env_id, horizon=H, warm_start=up)
            row["labels"] += x.shape[0]
            row["v0_as_is"] += int((a.iterations == 0).sum())
            row["v0_certified"] += int(a.converged.sum())
            row["v0_max_rel_cost"] = max(row["v0_max_rel_cost"],
                                         float((np.abs(a.cost - J) / scale).max()))
            row["now_as_is"] += int((b.iterations == 0).sum())
            row["now_certified"] += int(b.converged.sum())
            row["now_max_rel_drop"] = max(row["now_max_rel_drop"],
                                          float(((J - b.cost) / scale).max()))
            z = np.flatnonzero(s["t"][:] == 0)
            c = label(x[z], (lo[z], hi[z]), None if goal is None else goal[z], env_id=ds.env_id,
                      horizon=H, tol=p["tol"], max_iter=p["max_iter"],
                      decrease_tol=p.get("decrease_tol", 0.0))
            row["starts"] += z.size
            row["starts_bitwise"] += int((c.u == up[z]).all(axis=(1, 2)).sum())
            row["starts_max_du"] = max(row["starts_max_du"], float(np.abs(c.u - up[z]).max()))
            row["starts_max_rel_cost"] = max(row["starts_max_rel_cost"], float(
                (np.abs(c.cost - J[z]) / scale[z]).max()))
            row["starts_same_iterations"] += int((c.iterations == s["iterations"][:][z]).sum())
        row["seconds"] = time.perf_counter() - t0
        print(json.dumps(row), flush=True)
        out.append(row)
    boxddp = []
    for did in ("pendulum/boxddp-T10-v0", "cartpole-swingup/boxddp-T10-v0",
                "reacher/boxddp-T10-v0", "differential-drive/boxddp-T10-v0",
                "differential-drive-v1/boxddp-T10-v0"):
        # the T-step expert: every label solved from zeros, no retry; so is ours
        ds = kd.load(did)
        p = ds.metadata["expert"]["parameters"]
        row = {"id": did, "labels": 0, "certified_both": 0, "bitwise": 0,
               "same_iterations": 0, "max_du": 0.0, "max_rel_cost": 0.0}
        for split in ("train", "val", "test", "val_ood", "test_ood"):
            s = ds[split]
            x, lo, hi, u, J, cv, it = (s[k][:] for k in ("x_init", "u_lower", "u_upper", "u",
                                                        "cost", "converged", "iterations"))
            goal = s["goal"][:] if "goal" in s else None
            r = label(x, (lo, hi), goal, env_id=ds.env_id, horizon=int(p["horizon"]),
                      tol=p["tol"], max_iter=p["max_iter"], decrease_tol=0.0, retry=False)
            row["labels"] += x.shape[0]
            row["certified_both"] += int((r.converged & cv).sum())
            row["bitwise"] += int((r.u == u).all(axis=(1, 2)).sum())
            row["same_iterations"] += int((r.iterations == it).sum())
            row["max_du"] = max(row["max_du"], float(np.abs(r.u - u).max()))
            row["max_rel_cost"] = max(row["max_rel_cost"], float(
                (np.abs(r.cost - J) / np.maximum(1.0, np.abs(J))).max()))
        print(json.dumps(row), flush=True)
        boxddp.append(row)
    return {"recertify": out, "boxddp_cold": boxddp}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20, help="warm steps per env")
    ap.add_argument("--batch", type=int, default=40, help="episodes of the label-rate loop")
    ap.add_argument("--label-steps", type=int, default=10)
    ap.add_argument("--croc-python", default=CROC_PYTHON)
    ap.add_argument("--no-crocoddyl", action="store_true")
    ap.add_argument("--note", default="", help="recorded with the results (e.g. 'loaded machine')")
    ap.add_argument("--recertify", action="store_true", help="check the published mpc labels")
    ap.add_argument("--croc-worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.croc_worker:
        croc_worker(*args.croc_worker)
        return
    import numba
    import torch
    from common import write_results  # benchmarks/ is the script's dir

    if args.recertify:
        res = recertify()
        lines = ["# Published mpc labels (v0 and the dense v1) under the compiled Box-DDP", "",
                 args.note, "",
                 "Columns: labels re-solved from their stored plan under the file's own "
                 "certificate (as is = 0 iterations; max rel. cost move = "
                 "|ΔJ|/max(1, |J|)), under today's (with the decrease test), and every "
                 "episode start solved again from zeros (the generator's first solve).", "",
                 "| id | labels | own cert. as is | own certified | max rel. cost move | "
                 "today's cert. as is | today's certified | max rel. drop | starts bit for "
                 "bit | starts same iterations | starts max abs du | starts max rel. cost |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in res["recertify"]:
            lines.append(f"| {r['id']} | {r['labels']} | {r['v0_as_is']} | {r['v0_certified']} "
                         f"| {r['v0_max_rel_cost']:.1e} | {r['now_as_is']} | "
                         f"{r['now_certified']} | {r['now_max_rel_drop']:.1e} | "
                         f"{r['starts_bitwise']}/{r['starts']} | "
                         f"{r['starts_same_iterations']}/{r['starts']} | "
                         f"{r['starts_max_du']:.1e} | {r['starts_max_rel_cost']:.1e} |")
        lines += ["", "The T=10 boxddp sets (every label solved from zeros by the T-step "
                  "expert, its tol and max_iter, no retry), solved again from zeros:", "",
                  "| id | labels | certified (both) | bit for bit | same iterations | "
                  "max abs du | max rel. cost |", "|---|---|---|---|---|---|---|"]
        for r in res["boxddp_cold"]:
            lines.append(f"| {r['id']} | {r['labels']} | {r['certified_both']} | "
                         f"{r['bitwise']} | {r['same_iterations']} | {r['max_du']:.1e} | "
                         f"{r['max_rel_cost']:.1e} |")
        write_results("expert_step_recertify", {"note": args.note, **res},
                      "\n".join(lines) + "\n")
        return

    import kcpo_gym  # noqa: F401
    from kcpo_gym.envs import system
    from kcpo_gym.experts.mpc import MPC_HORIZONS

    torch.set_num_threads(1)
    numba.set_num_threads(1)
    envs = {system(short).env_id: H for short, H in MPC_HORIZONS.items()}
    steps = [warm_steps(e, H, args.steps) for e, H in envs.items()]
    for r in steps:
        print(f"{r['env']:28s} H={r['H']:3d}  today {r['today_ms']:8.2f} ms  compiled "
              f"{r['compiled_ms']:6.3f} ms  ({r['ratio']:.0f}x)", flush=True)
    rates = []
    for e, H in envs.items():
        for threads in (2, 1):
            rates.append(label_rate(e, H, args.batch, args.label_steps, threads))
            r = rates[-1]
            print(f"{e:28s} {threads} thread(s): {r['labels_per_s']:9.0f} certified labels/s",
                  flush=True)
    croc = None if args.no_crocoddyl else run_crocoddyl(
        args.croc_python, args.steps, next(r for r in steps if r["H"] == 20
                                           and "DifferentialDrive" in r["env"]))
    if croc:
        print(f"unicycle H=20: ours {croc['ours_unicycle']['ms']:.3f} ms, crocoddyl "
              f"{croc['unicycle']['ms']:.3f} ms ({croc['ratio_unicycle_like_for_like']:.2f}x)")
        print(f"crocoddyl {croc['version']}: unicycle H=20 {croc['unicycle']['ms']:.3f} ms, "
              f"differential drive (Python model) {croc['differential_drive']['ms']:.3f} ms; "
              f"ours/unicycle {croc['ratio_ours_to_unicycle']:.1f}x, ours/Python model "
              f"{croc['ratio_ours_to_python_model']:.2f}x", flush=True)
    payload = {"note": args.note, "warm_step": steps, "label_rate": rates, "crocoddyl": croc,
               "targets": {"warm_step_ms": TARGET_STEP_MS, "ratio_crocoddyl": TARGET_CROC_RATIO},
               "numba": numba.__version__, "torch_threads": 1}
    lines = ["# The MPC expert's warm step: torch Box-DDP vs compiled", "",
             f"{args.note}".strip(), "",
             "| env | H | today ms | compiled ms | ratio | iterations (today / compiled) |",
             "|---|---|---|---|---|---|"]
    for r in steps:
        lines.append(f"| {r['env']} | {r['H']} | {r['today_ms']:.2f} | {r['compiled_ms']:.3f} | "
                     f"{r['ratio']:.0f}x | {r['today_iterations_median']:.0f} / "
                     f"{r['compiled_iterations_median']:.0f} |")
    lines += ["", f"Target: warm step <= {TARGET_STEP_MS} ms per env (batch 1, one thread).", "",
              "| env | threads | certified labels/s | batch x steps |", "|---|---|---|---|"]
    for r in rates:
        lines.append(f"| {r['env']} | {r['threads']} | {r['labels_per_s']:.0f} | "
                     f"{r['batch']} x {r['steps']} |")
    def per_it(r: dict) -> float:
        return 1e3 * r["ms"] / max(1.0, r["iterations_median"])

    if croc:
        lines += ["", f"crocoddyl {croc['version']} SolverBoxDDP, warm step, one thread: "
                  f"unicycle H=20 {croc['unicycle']['ms']:.3f} ms (median "
                  f"{croc['unicycle']['iterations_median']:.0f} iterations); our "
                  f"differential-drive-v1 as a Python action model H=20 "
                  f"{croc['differential_drive']['ms']:.3f} ms. Ours (differential-drive-v1, "
                  f"H=20) / crocoddyl unicycle: {croc['ratio_ours_to_unicycle']:.1f}x (target "
                  f"<= {TARGET_CROC_RATIO:.0f}x); ours / crocoddyl on the Python model: "
                  f"{croc['ratio_ours_to_python_model']:.2f}x.", "",
                  f"Like for like, crocoddyl's unicycle problem (H=20, box ±1, its cost) in our "
                  f"compiled Box-DDP (the mpc certificate, `solve_arrays` without `label`'s "
                  f"checks): {croc['ours_unicycle']['ms']:.3f} ms (median "
                  f"{croc['ours_unicycle']['iterations_median']:.0f} iterations), "
                  f"{croc['ratio_unicycle_like_for_like']:.2f}x crocoddyl; the plans' costs "
                  f"agree within {croc['unicycle_max_rel_cost_diff']:.1e} (relative). Per "
                  f"iteration: ours {per_it(croc['ours_unicycle']):.1f} µs, crocoddyl "
                  f"{per_it(croc['unicycle']):.1f} µs (the certificates differ: ours the "
                  f"residual <= 1e-5 and the decrease test, crocoddyl th_stop "
                  f"{croc['unicycle']['th_stop']:g})."]
    path = write_results("expert_step", payload, "\n".join(lines) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
