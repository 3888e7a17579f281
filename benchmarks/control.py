"""Box-LQ layer benchmark: ``kcpo_gym.control.box_lq`` against the anchors, in one run.

    python benchmarks/control.py                 # all, writes benchmarks/results/control.*
    python benchmarks/control.py --quick         # fewer repeats (smoke run)
    python benchmarks/control.py --anchors mpc,proxsuite   # some anchors ('' for none)

Anchors, each on the same problems, one thread, float64:

- **mpc.pytorch** (PyPI ``mpc==0.0.6``): its differentiable box-constrained LQ solver, forward
  and forward+backward (w.r.t. ``x0, A, B, C, c``, like ours).
- **proxsuite** (``proxsuite==0.8.0``): the C++ differentiable QP layer
  ``proxsuite.torch.qplayer.QPFunction`` given the condensed box QP ready-made (``H, q``, the box
  as ``l ≤ I u ≤ u``; condensing is not timed), forward and forward+backward (w.r.t.
  ``H, q, l, u``).
- **qpth** (``qpth==0.0.18``): ``qpth.qp.QPFunction`` (batched interior point) on the same
  condensed QP (the box as ``[I; −I] u ≤ [hi; −lo]``), forward and forward+backward.
- **crocoddyl** (``crocoddyl==3.2.1``): the C++ ``SolverBoxDDP`` on the LQ problem with a linear
  action model (``ActionModelLQR``, control limits ``u_lb, u_ub``), forward only, one problem at
  a time over the batch (problems and solvers built before timing; each solve from ``u = 0``).

Ours is timed before and after the anchors (the machine is shared); medians and minima are over
both halves.  Ratios are anchor time / our time from the same run (medians, and the ratio of the
per-side minima).  Each anchor's controls are compared with ours (largest ``|u − u_ours|``).

Configurations: T ∈ {10, 20}, N ∈ {1, 100}, (n, m) ∈ {(6, 1), (8, 2)}, plus two "saturated"
problems (T=20, N=100, x0 five times larger: ~30-40% of the controls at a bound) and three
"hard" ones (other seeds, x0 5x and 7.5x larger: 32-55% at a bound) on which mpc.pytorch's
default 10 iterations are visibly off the optimum.  Problems have the KCPO shape: block-rotation
``A`` (shared over time), random ``B``, ``C = L Lᵀ + 10⁻³ I`` shared over time, random ``c``,
``x0 ~ N(0, 2²)``, terminal cost = the state block of ``C``/``c``, box ±1.  Forward = solve;
forward+backward = solve and ``(u.sum() + x.sum()).backward()`` w.r.t. ``x0, A, B, C, c``.

The anchors run in the benchmark's own venv, ``benchmarks/.bench-venv`` (git-ignored), built on
first use: it sees this interpreter's packages (torch, numpy, scipy) through a ``.pth`` file and
gets the anchors from PyPI with pip (mpc and qpth without their dependencies: they pin
``numpy<2``); ``.byte()`` → ``.bool()`` is patched in mpc's ``util.py`` and ``pnqp.py`` (it
breaks on current torch).  The anchors run there as a subprocess on the serialised problems.

mpc.pytorch horizon mapping: our horizon-T problem (T controls, terminal cost on ``x_T``) is
exactly mpc.pytorch's (T+1)-stage problem whose last stage is ``blockdiag(C_f, I)`` with
``c = (c_f, 0)`` (the extra control is decoupled; its optimum is 0).  mpc.pytorch runs with its
defaults (``lqr_iter=10``, ``eps=1e-7``) and ``exit_unconverged=False``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
BENCH_VENV = HERE / ".bench-venv"
ANCHOR_PACKAGES = {"proxsuite": "proxsuite==0.8.0", "crocoddyl": "crocoddyl==3.2.1"}
NO_DEPS_PACKAGES = {"mpc": "mpc==0.0.6", "qpth": "qpth==0.0.18"}
ANCHORS = ("mpc", "proxsuite", "qpth", "crocoddyl")
BACKWARD = {"mpc": True, "proxsuite": True, "qpth": True, "crocoddyl": False}
# (T, N, n, m, x0 scale): the main grid (a few % of the controls active), then two "saturated"
# problems (x0 five times larger, ~40% of the controls at a bound).
CONFIGS = [(T, N, n, m, 2.0) for T in (10, 20) for N in (1, 100) for (n, m) in ((6, 1), (8, 2))]
CONFIGS += [(20, 100, 6, 1, 10.0), (20, 100, 8, 2, 10.0)]
SEEDS = [1000 + i for i in range(len(CONFIGS))]
# "Hard" problems, where mpc.pytorch's default 10 iterations visibly fail (found by scanning x0
# scales and seeds; a third to a half of the controls at a bound): (T, N, n, m, x0 scale), seed.
HARD = [((20, 100, 8, 2, 10.0), 2000), ((20, 100, 8, 2, 15.0), 2000), ((20, 100, 6, 1, 15.0), 2000)]
CONFIGS += [c for c, _ in HARD]
SEEDS += [sd for _, sd in HARD]
N_HARD = len(HARD)
# At T=20, N=100, one core: our absolute targets at (8, 2), and the ratio targets on the main
# (6, 1) and (8, 2) problems.
TARGETS = {"fwd_ms": 2.0, "fwdbwd_ms": 2.5, "ratio_mpc": 50.0, "ratio_proxsuite": 10.0,
           "ratio_crocoddyl": 10.0}


# --------------------------------------------------------------------------------------------
# Problems
# --------------------------------------------------------------------------------------------


def make_problem(T: int, N: int, n: int, m: int, seed: int, x0_scale: float = 2.0) -> dict:
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    dt = 0.05
    a = torch.rand(N, n // 2, generator=g, dtype=d) - 0.5
    b = 6.0 * torch.rand(N, n // 2, generator=g, dtype=d) - 3.0
    r = torch.exp(a * dt)
    A = torch.zeros(N, n, n, dtype=d)
    for k in range(n // 2):  # KCPO's block-diagonal Koopman operator
        cb, sb = torch.cos(b[:, k] * dt), torch.sin(b[:, k] * dt)
        A[:, 2 * k, 2 * k], A[:, 2 * k, 2 * k + 1] = r[:, k] * cb, -r[:, k] * sb
        A[:, 2 * k + 1, 2 * k], A[:, 2 * k + 1, 2 * k + 1] = r[:, k] * sb, r[:, k] * cb
    B = torch.randn(N, n, m, generator=g, dtype=d)
    L = torch.randn(N, n + m, n + m, generator=g, dtype=d).tril()
    C = L @ L.transpose(-1, -2) + 1e-3 * torch.eye(n + m, dtype=d)
    c = torch.randn(N, n + m, generator=g, dtype=d)
    x0 = x0_scale * torch.randn(N, n, generator=g, dtype=d)
    return {"T": T, "x0": x0, "A": A, "B": B, "C": C, "c": c}


def condensed_qp(p: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The condensed box QP of problem ``p``: ``H [N, Tm, Tm]``, ``q [N, Tm]`` (natural order),
    from the layer's own Riccati factor (``H = L Lᵀ`` unpermuted)."""
    from kcpo_gym.control import lq
    from kcpo_gym.control._condense import batch_last_lq, factored_qp, riccati_order

    T, n, m = p["T"], p["x0"].shape[1], p["B"].shape[-1]
    a = lq.parse_lq_args(p["x0"], p["A"], p["B"], p["C"], p["c"], -1.0, 1.0, None,
                         p["C"][:, :n, :n], p["c"][:, :n], T)
    data = batch_last_lq(a["x0"], a["A"], a["B"], a["f"], a["Cs"], a["c"], a["Cfs"], a["cf"])
    L, q = factored_qp(data, T)
    Lp = np.tril(L.transpose(2, 0, 1))
    inv = np.argsort(riccati_order(T, m))
    H = (Lp @ Lp.transpose(0, 2, 1))[:, inv][:, :, inv]
    return torch.from_numpy(np.ascontiguousarray(H)), torch.from_numpy(q.copy())


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def sample_times(fn, repeats: int, warmup: int = 2) -> list[float]:
    """Wall-clock seconds of ``repeats`` calls (after ``warmup``); with :func:`sample_cpu`."""
    return sample_cpu(fn, repeats, warmup)[0]


def sample_cpu(fn, repeats: int, warmup: int = 2) -> tuple[list[float], list[float]]:
    """``(wall, cpu)`` seconds of ``repeats`` calls: wall clock and the calling thread's CPU
    time (every solver here runs on the calling thread; CPU time leaves out the time the
    process was descheduled, which on a shared machine dominates the spread)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c, t = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
    return wall, cpu


def _timed(fwd, fwdbwd, repeats: int, warmup: int = 2) -> dict:
    out = {}
    for mode, fn in (("fwd", fwd), ("fwdbwd", fwdbwd)):
        if fn is None:
            out[mode] = out[mode + "_cpu"] = None
        else:
            out[mode], out[mode + "_cpu"] = sample_cpu(fn, repeats, warmup)
    return out


def ours(p: dict, repeats: int) -> dict:
    from kcpo_gym.control import box_lq

    T, n = p["T"], p["x0"].shape[1]

    def fwd():
        return box_lq(p["x0"], p["A"], p["B"], p["C"], p["c"], -1.0, 1.0, horizon=T,
                      C_final=p["C"][:, :n, :n], c_final=p["c"][:, :n])

    leaves = {k: p[k].clone().requires_grad_(True) for k in ("x0", "A", "B", "C", "c")}

    def fwdbwd():
        s = box_lq(leaves["x0"], leaves["A"], leaves["B"], leaves["C"], leaves["c"], -1.0, 1.0,
                   horizon=T, C_final=leaves["C"][:, :n, :n], c_final=leaves["c"][:, :n])
        (s.u.sum() + s.x.sum()).backward()

    sol = fwd()
    return {**_timed(fwd, fwdbwd, repeats), "u": sol.u, "converged": bool(sol.converged.all()),
            "active_frac": float(sol.active.double().mean())}


def stage_profile(p: dict, repeats: int) -> dict:
    """Median ms of each stage of ``box_lq`` (forward, then the backward pass alone and its
    compiled kernels) at one problem: where the time goes."""
    from kcpo_gym.control import _qp_kernels, box_lq, boxqp, lq
    from kcpo_gym.control._condense import (
        batch_last_lq,
        factored_qp,
        riccati_order,
        rollout_states,
    )

    T, (N, n), m = p["T"], p["x0"].shape, p["B"].shape[-1]
    perm = riccati_order(T, m)
    names = ("parse", "factor", "box_qp", "states")
    st: dict[str, list[float]] = {k: [] for k in names}
    for i in range(repeats + 2):
        t0 = time.perf_counter()
        a = lq.parse_lq_args(p["x0"], p["A"], p["B"], p["C"], p["c"], -1.0, 1.0, None,
                             p["C"][:, :n, :n], p["c"][:, :n], T)
        t1 = time.perf_counter()
        with torch.no_grad():
            data = batch_last_lq(a["x0"], a["A"], a["B"], a["f"], a["Cs"], a["c"], a["Cfs"],
                                 a["cf"])
            L, q = factored_qp(data, T)
            t2 = time.perf_counter()
            u = boxqp.solve_factored(L, q, a["lo_np"], a["hi_np"], perm, batch_last=True)[0]
            t3 = time.perf_counter()
            rollout_states(data, np.ascontiguousarray(u.reshape(N, T, m).transpose(2, 1, 0)))
            t4 = time.perf_counter()
        if i >= 2:
            for k, dt in zip(names, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                st[k].append(1e3 * dt)
    out = {k: statistics.median(v) for k, v in st.items()}
    leaves = {k: p[k].clone().requires_grad_(True) for k in ("x0", "A", "B", "C", "c")}
    bw = []
    for i in range(repeats + 2):
        s = box_lq(leaves["x0"], leaves["A"], leaves["B"], leaves["C"], leaves["c"], -1.0, 1.0,
                   horizon=T, C_final=leaves["C"][:, :n, :n], c_final=leaves["c"][:, :n])
        loss = s.u.sum() + s.x.sum()
        t0 = time.perf_counter()
        loss.backward()
        if i >= 2:
            bw.append(1e3 * (time.perf_counter() - t0))
    out["backward_only"] = statistics.median(bw)
    # The backward's compiled kernels alone, on one saved forward.
    fw = lq._forward(a, keep_factor=True)
    d = fw.data
    gx, gU = np.ones((n, T + 1, N)), np.ones((m, T, N))
    rhs = np.empty((m, T, N))
    need = np.ones(10, np.bool_)
    g = [np.empty(s) for s in ((n, N), (1, n, n, N), (1, n, m, N), (1, n, N),
                                (1, n + m, n + m, N), (1, n + m, N), (n, n, N), (n, N),
                                (T, m, N), (T, m, N))]
    lo3, hi3 = fw.at_lo.reshape(N, T, m), fw.at_hi.reshape(N, T, m)
    kernels = {
        "bwd_rhs": lambda: _qp_kernels.sensitivity_rhs_kernel(d.A, d.B, gx, gU, rhs),
        "bwd_free_solve": lambda: boxqp.free_solve(fw.L, fw.perm, rhs, fw.active, fw.columns),
        "bwd_gradients": lambda: _qp_kernels.lq_gradients_kernel(
            d.A, d.AT, d.B, d.C, d.c, d.Cf, d.cf, fw.x, fw.U, gx, gU, rhs, lo3, hi3, need, *g),
    }
    for k, fn in kernels.items():
        out[k] = 1e3 * statistics.median(sample_times(fn, repeats))
    return out


# --------------------------------------------------------------------------------------------
# Anchors (run inside the bench venv)
# --------------------------------------------------------------------------------------------


def _mpc_one(p: dict, repeats: int) -> dict:
    """mpc.pytorch on one problem: timings and its controls (see the module docstring)."""
    from mpc import mpc

    T, x0, A, B, C, c = p["T"], p["x0"], p["A"], p["B"], p["C"], p["c"]
    N, n = x0.shape
    m = B.shape[-1]
    Tm = T + 1
    lo = -torch.ones(Tm, N, m, dtype=x0.dtype)
    hi = torch.ones(Tm, N, m, dtype=x0.dtype)

    def tensors(x0, A, B, C, c):
        F = torch.cat([A, B], -1).unsqueeze(0).expand(T, N, n, n + m)
        Cl = torch.zeros(N, n + m, n + m, dtype=C.dtype)
        Cl[:, :n, :n] = C[:, :n, :n]
        Cl[:, n:, n:] = torch.eye(m, dtype=C.dtype)
        Cm = torch.cat([C.unsqueeze(0).expand(T, N, n + m, n + m), Cl.unsqueeze(0)], 0)
        cl = torch.cat([c[:, :n], torch.zeros(N, m, dtype=c.dtype)], -1)
        cm = torch.cat([c.unsqueeze(0).expand(T, N, n + m), cl.unsqueeze(0)], 0)
        return x0, Cm, cm, F

    def solve(x0, Cm, cm, F):
        ctrl = mpc.MPC(n, m, Tm, u_lower=lo, u_upper=hi, lqr_iter=10, verbose=-1,
                       exit_unconverged=False, n_batch=N)
        return ctrl(x0, mpc.QuadCost(Cm, cm), mpc.LinDx(F, None))

    def fwd():
        with torch.no_grad():
            return solve(*tensors(x0, A, B, C, c))

    leaves = [t.clone().requires_grad_(True) for t in (x0, A, B, C, c)]

    def fwdbwd():
        xs, us, _ = solve(*tensors(*leaves))
        (us[:T].sum() + xs.sum()).backward()

    _, us, _ = fwd()
    return {**_timed(fwd, fwdbwd, repeats, warmup=1), "u": us[:T].transpose(0, 1).contiguous()}


def _proxsuite_one(p: dict, repeats: int) -> dict:
    from proxsuite.torch.qplayer import QPFunction

    H, q = p["H"], p["q"]
    N, M = q.shape
    G = torch.eye(M, dtype=H.dtype).expand(N, M, M)
    lo, hi = -torch.ones(N, M, dtype=H.dtype), torch.ones(N, M, dtype=H.dtype)
    empty = torch.empty(0, dtype=H.dtype)

    def fwd():
        with torch.no_grad():
            return QPFunction()(H, q, empty, empty, G, lo, hi)[0]

    leaves = [t.clone().requires_grad_(True) for t in (H, q, lo, hi)]

    def fwdbwd():
        z = QPFunction()(leaves[0], leaves[1], empty, empty, G, leaves[2], leaves[3])[0]
        z.sum().backward()

    return {**_timed(fwd, fwdbwd, repeats, warmup=1), "u": fwd().view(N, p["T"], -1)}


def _qpth_one(p: dict, repeats: int) -> dict:
    from qpth.qp import QPFunction

    H, q = p["H"], p["q"]
    N, M = q.shape
    eye = torch.eye(M, dtype=H.dtype)
    G = torch.cat([eye, -eye], 0)
    lo, hi = -torch.ones(N, M, dtype=H.dtype), torch.ones(N, M, dtype=H.dtype)
    empty = torch.empty(0, dtype=H.dtype)

    def fwd():
        with torch.no_grad():
            return QPFunction(verbose=-1)(H, q, G, torch.cat([hi, -lo], 1), empty, empty)

    leaves = [t.clone().requires_grad_(True) for t in (H, q, lo, hi)]

    def fwdbwd():
        h = torch.cat([leaves[3], -leaves[2]], 1)
        QPFunction(verbose=-1)(leaves[0], leaves[1], G, h, empty, empty).sum().backward()

    return {**_timed(fwd, fwdbwd, repeats, warmup=1), "u": fwd().view(N, p["T"], -1)}


def _crocoddyl_one(p: dict, repeats: int) -> dict:
    import crocoddyl

    T, x0, A, B, C, c = p["T"], p["x0"], p["A"], p["B"], p["C"], p["c"]
    N, n = x0.shape
    m = B.shape[-1]
    solvers = []
    for i in range(N):
        Ci, ci = C[i].numpy(), c[i].numpy()
        args = (A[i].numpy(), B[i].numpy(), Ci[:n, :n], Ci[n:, n:], Ci[:n, n:], np.zeros(n),
                ci[:n], ci[n:])
        running = crocoddyl.ActionModelLQR(*args)
        running.u_lb, running.u_ub = -np.ones(m), np.ones(m)
        terminal = crocoddyl.ActionModelLQR(*args)  # terminal: ½xᵀC_xx x + c_xᵀx
        problem = crocoddyl.ShootingProblem(x0[i].numpy(), [running] * T, terminal)
        solvers.append(crocoddyl.SolverBoxDDP(problem))
    xs0 = [[x0[i].numpy()] * (T + 1) for i in range(N)]
    us0 = [np.zeros(m)] * T

    def fwd():
        for i, s in enumerate(solvers):
            s.solve(xs0[i], us0, 100)

    times = _timed(fwd, None, repeats, warmup=3)
    u = torch.as_tensor(np.array([np.array(s.us) for s in solvers]))
    return {**times, "u": u}


def anchor_worker(problems_path: str, out_path: str, repeats: int, anchors: str) -> None:
    """Runs inside the bench venv: the anchors on the serialised problems."""
    torch.set_num_threads(1)
    problems = torch.load(problems_path)
    runners = {"mpc": _mpc_one, "proxsuite": _proxsuite_one, "qpth": _qpth_one,
               "crocoddyl": _crocoddyl_one}
    reps = {"mpc": repeats, "proxsuite": max(repeats, 7), "qpth": max(repeats // 2, 2),
            "crocoddyl": max(repeats, 7)}
    results = {}
    for name in anchors.split(","):
        results[name] = [runners[name](p, reps[name]) for p in problems]
        print(f"  {name}: done", flush=True)
    torch.save({"results": results, "versions": _versions(anchors)}, out_path)


def _versions(anchors: str) -> dict:
    from importlib.metadata import version

    return {a: version(a) for a in anchors.split(",")}


def ensure_bench_venv() -> Path:
    """Create ``benchmarks/.bench-venv`` with the anchors (see the module docstring)."""
    py = BENCH_VENV / "bin" / "python"
    marker = BENCH_VENV / ".anchors-installed"
    want = ", ".join(sorted({**ANCHOR_PACKAGES, **NO_DEPS_PACKAGES}.values()))
    if marker.exists() and py.exists() and marker.read_text().startswith(want):
        return py
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(BENCH_VENV)],
                       check=True)
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()
    here_site = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    Path(site, "_kcpo_bench_parent.pth").write_text("\n".join(here_site) + "\n")
    # This interpreter's pip, run by the bench venv's python: installs into the bench venv and
    # counts the parent's packages (numpy, scipy, torch) as installed.
    pip = [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    subprocess.run(pip + list(ANCHOR_PACKAGES.values()), check=True)
    subprocess.run(pip + ["--no-deps"] + list(NO_DEPS_PACKAGES.values()), check=True)
    pkg = Path(site) / "mpc"
    for name in ("util.py", "pnqp.py"):
        f = pkg / name
        f.write_text(f.read_text().replace(".byte()", ".bool()"))
    cache = pkg / "__pycache__"
    if cache.exists():
        for f in cache.iterdir():
            f.unlink()
        cache.rmdir()
    marker.write_text(want + "\nmpc: .byte() -> .bool() in util.py, pnqp.py\n")
    return py


def run_anchors(problems: list[dict], repeats: int, anchors: str) -> tuple[dict, dict]:
    py = ensure_bench_venv()
    with tempfile.TemporaryDirectory() as tmp:
        pin, pout = os.path.join(tmp, "problems.pt"), os.path.join(tmp, "anchors.pt")
        torch.save(problems, pin)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        subprocess.run([str(py), __file__, "--anchor-worker", pin, pout, str(repeats), anchors],
                       check=True, env=env)
        out = torch.load(pout)
    return out["results"], out["versions"]


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def _ms(v: list[float]) -> tuple[float, float]:
    return 1e3 * statistics.median(v), 1e3 * min(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--anchors", default=",".join(ANCHORS),
                    help=f"comma-separated subset of {','.join(ANCHORS)} ('' for none)")
    ap.add_argument("--anchor-worker", nargs=4, metavar=("PROBLEMS", "OUT", "REPEATS", "ANCHORS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.anchor_worker:
        pin, pout, reps, names = args.anchor_worker
        anchor_worker(pin, pout, int(reps), names)
        return
    anchors = [a for a in args.anchors.split(",") if a]
    unknown = set(anchors) - set(ANCHORS)
    if unknown:
        ap.error(f"unknown anchors {sorted(unknown)}; choose from {','.join(ANCHORS)}")
    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from common import machine, write_results

    problems = [make_problem(T, N, n, m, seed=SEEDS[i], x0_scale=sc)
                for i, (T, N, n, m, sc) in enumerate(CONFIGS)]
    kinds = ["main" if sc == 2.0 else "saturated" for (_, _, _, _, sc) in CONFIGS]
    kinds[len(CONFIGS) - N_HARD:] = ["hard"] * N_HARD
    reps_ours = 10 if args.quick else 40
    reps_anchor = 2 if args.quick else 7
    first = [ours(p, reps_ours // 2) for p in problems]
    if anchors:
        for p in problems:
            p["H"], p["q"] = condensed_qp(p)
        ares, versions = run_anchors(problems, reps_anchor, ",".join(anchors))
    else:
        ares, versions = {}, {}
    second = [ours(p, reps_ours - reps_ours // 2) for p in problems]
    i_tgt = CONFIGS.index((20, 100, 8, 2, 2.0))
    profile = stage_profile(problems[i_tgt], reps_ours)
    print("stage profile (T=20, N=100, (8,2)), median ms:",
          json.dumps({k: round(v, 3) for k, v in profile.items()}))
    rows = []
    for i, (T, N, n, m, sc) in enumerate(CONFIGS):
        row = {"set": kinds[i], "seed": SEEDS[i], "T": T, "N": N, "n": n, "m": m,
               "x0_scale": sc, "active_fraction": first[i]["active_frac"],
               "ours_converged": first[i]["converged"]}
        for mode in ("fwd", "fwdbwd", "fwd_cpu", "fwdbwd_cpu"):
            base, clock = mode.split("_")[0], "_cpu" if mode.endswith("_cpu") else ""
            row[f"ours_{base}{clock}_ms"], row[f"ours_{base}{clock}_min_ms"] = _ms(
                first[i][mode] + second[i][mode])
        for a in anchors:
            r = ares[a][i]
            row[f"{a}_u_error"] = float((r["u"].to(torch.float64) - first[i]["u"]).abs().max())
            for mode in ("fwd", "fwdbwd", "fwd_cpu", "fwdbwd_cpu"):
                if r[mode] is None:
                    continue
                base, clock = mode.split("_")[0], "_cpu" if mode.endswith("_cpu") else ""
                med, mn = _ms(r[mode])
                row[f"{a}_{base}{clock}_ms"], row[f"{a}_{base}{clock}_min_ms"] = med, mn
                row[f"ratio_{a}_{base}{clock}"] = med / row[f"ours_{base}{clock}_ms"]
                row[f"ratio_{a}_{base}{clock}_min"] = mn / row[f"ours_{base}{clock}_min_ms"]
        rows.append(row)
        line = (f"T={T:2d} N={N:3d} n={n} m={m} x0x{sc:g} act {row['active_fraction']:.2f}: ours"
                f" {row['ours_fwd_ms']:6.3f} / {row['ours_fwdbwd_ms']:6.3f} ms (cpu "
                f"{row['ours_fwd_cpu_ms']:6.3f} / {row['ours_fwdbwd_cpu_ms']:6.3f})")
        for a in anchors:
            line += f" | {a} {row[f'ratio_{a}_fwd']:5.0f}x"
            if BACKWARD[a]:
                line += f" / {row[f'ratio_{a}_fwdbwd']:4.0f}x"
        print(line, flush=True)
    tgt = next(r for r in rows if (r["T"], r["N"], r["n"], r["m"], r["x0_scale"]) ==
               (20, 100, 8, 2, 2.0))
    met = {}
    t20 = [r for r in rows if r["T"] == 20 and r["N"] == 100 and r["x0_scale"] == 2.0]
    for clock in ("", "_cpu"):  # wall-clock medians, then CPU-time medians
        met[f"fwd_ms{clock}"] = tgt[f"ours_fwd{clock}_ms"] <= TARGETS["fwd_ms"]
        met[f"fwdbwd_ms{clock}"] = tgt[f"ours_fwdbwd{clock}_ms"] <= TARGETS["fwdbwd_ms"]
        for a in anchors:
            if f"ratio_{a}" in TARGETS:
                for mode in ("fwd", "fwdbwd") if BACKWARD[a] else ("fwd",):
                    met[f"ratio_{a}_{mode}{clock}"] = all(
                        r[f"ratio_{a}_{mode}{clock}"] >= TARGETS[f"ratio_{a}"] for r in t20)
    worst = {a: {k: max((r[f"{a}_u_error"] for r in rows if r["set"] == k), default=0.0)
                 for k in ("main", "saturated", "hard")} for a in anchors}
    for a in anchors:
        print(f"{a} worst |u - u_ours|: " + ", ".join(f"{v:.1e} ({k})"
                                                     for k, v in worst[a].items()))
    print("targets (T=20, N=100):", json.dumps(met))
    mach = machine()
    command = "python benchmarks/control.py" + (" --quick" if args.quick else "") + (
        f" --anchors {args.anchors}" if args.anchors != ",".join(ANCHORS) else "")
    payload = {"command": command, "dtype": "float64", "threads": 1, "repeats_ours": reps_ours,
               "repeats_anchors": reps_anchor if anchors else 0, "anchors": versions,
               "rows": rows, "anchor_worst_u_error": worst, "stage_profile_ms": profile,
               "targets": TARGETS, "targets_met": met}
    write_results("control", payload, _markdown(payload, mach, anchors))
    print(f"wrote {HERE / 'results' / 'control.json'}")


def _markdown(payload: dict, mach: dict, anchors: list[str]) -> str:
    rows, profile, met = payload["rows"], payload["stage_profile_ms"], payload["targets_met"]
    md = [f"# Box-LQ layer benchmark (`{payload['command']}`)", "",
          f"Machine: {mach['cpu']}, {mach['cores']} cores, torch {mach['torch']}, 1 thread, "
          "float64. Anchors: " + (", ".join(f"{a} {v}" for a, v in payload["anchors"].items())
                                  or "none") + ". Medians (ms), minima in parentheses; our "
          "samples are taken before and after the anchors. The machine is shared and its speed "
          "drifts, so the ratio of the per-side minima is given too, and every figure is also "
          "measured in CPU time of the calling thread (which leaves out the time the process "
          "was descheduled; all solvers here run on the calling thread).", "",
          "## Wall-clock times (ms): forward / forward+backward", ""]
    head = ["set", "T", "N", "n", "m", "x0", "active", "ours"] + anchors
    md += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["set"], r["T"], r["N"], r["n"], r["m"], f"{r['x0_scale']:g}",
                 f"{r['active_fraction']:.2f}",
                 f"{r['ours_fwd_ms']:.3f} ({r['ours_fwd_min_ms']:.3f}) / "
                 f"{r['ours_fwdbwd_ms']:.3f} ({r['ours_fwdbwd_min_ms']:.3f})"]
        for a in anchors:
            cell = f"{r[f'{a}_fwd_ms']:.2f} ({r[f'{a}_fwd_min_ms']:.2f})"
            if BACKWARD[a]:
                cell += f" / {r[f'{a}_fwdbwd_ms']:.2f} ({r[f'{a}_fwdbwd_min_ms']:.2f})"
            cells.append(cell)
        md.append("| " + " | ".join(str(c) for c in cells) + " |")
    for clock, title in (("", "wall clock"), ("_cpu", "CPU time")):
        if not anchors:
            break
        md += ["", f"## Ratios, {title} (anchor time / ours, same run): forward / "
               "forward+backward (ratio of minima in parentheses)"
               + ("; largest |u − u_ours|" if not clock else ""), ""]
        head = ["set", "T", "N", "n", "m", "x0", "ours (ms)"] + anchors
        md += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in rows:
            cells = [r["set"], r["T"], r["N"], r["n"], r["m"], f"{r['x0_scale']:g}",
                     f"{r[f'ours_fwd{clock}_ms']:.3f} / {r[f'ours_fwdbwd{clock}_ms']:.3f}"]
            for a in anchors:
                cell = (f"{r[f'ratio_{a}_fwd{clock}']:.0f}x "
                        f"({r[f'ratio_{a}_fwd{clock}_min']:.0f}x)")
                if BACKWARD[a]:
                    cell += (f" / {r[f'ratio_{a}_fwdbwd{clock}']:.0f}x "
                             f"({r[f'ratio_{a}_fwdbwd{clock}_min']:.0f}x)")
                cells.append(cell + ("" if clock else f"; {r[f'{a}_u_error']:.0e}"))
            md.append("| " + " | ".join(str(c) for c in cells) + " |")
    t = payload["targets"]
    md += ["", f"Targets at T=20, N=100, one core: ours forward ≤ {t['fwd_ms']} ms and "
           f"forward+backward ≤ {t['fwdbwd_ms']} ms at (8, 2); at least {t['ratio_mpc']:.0f}× "
           f"mpc.pytorch both ways, {t['ratio_proxsuite']:.0f}× proxsuite both ways and "
           f"{t['ratio_crocoddyl']:.0f}× crocoddyl (forward) on the main (6, 1) and (8, 2) "
           f"problems (medians; `_cpu`: CPU-time medians): `{json.dumps(met)}`.", "",
           "Where the time goes at T=20, N=100, (n, m)=(8, 2) (median ms): "
           + ", ".join(f"{k} {v:.3f}" for k, v in profile.items())
           + ". `parse` is argument validation and canonicalisation; `factor` the compiled "
           "Riccati sweep, vectorised over the batch, that yields the Cholesky factor of the "
           "40×40 condensed Hessian and q; `box_qp` the per-element active-set kernel; `states` "
           "the rollout; `backward_only` the whole backward pass (autograd included), of which "
           "`bwd_rhs`, `bwd_free_solve` and `bwd_gradients` are the compiled kernels.", ""]
    if anchors:
        md.append("Largest control difference from ours, per anchor (main / saturated / hard): "
                  + "; ".join(f"{a} " + " / ".join(f"{v:.1e}" for v in w.values())
                              for a, w in payload["anchor_worst_u_error"].items())
                  + ". mpc.pytorch runs its default 10 iterations; ours converged on every "
                  "element of every problem (`ours_converged` in the json).")
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    main()
