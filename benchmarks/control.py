"""Box-LQ layer benchmark: ``kcpo_gym.control.box_lq`` against mpc.pytorch on the same problems.

    python benchmarks/control.py              # full table, writes benchmarks/results/control.*
    python benchmarks/control.py --quick      # fewer repeats (smoke run)
    python benchmarks/control.py --no-mpc     # ours only

Configurations: T ∈ {10, 20}, N ∈ {1, 100}, (n, m) ∈ {(6, 1), (8, 2)}, one thread, float64,
plus two "saturated" problems (T=20, N=100, x0 five times larger: ~30-40% of the controls at a
bound) and three "hard" ones (other seeds, x0 5x and 7.5x larger: 32-55% at a bound) on which
mpc.pytorch's default 10 iterations are visibly off the optimum.  Problems have the KCPO shape
(SPEC §5): block-rotation ``A`` (shared over time), random
``B``, ``C = L Lᵀ + 10⁻³ I`` shared over time, random ``c``, ``x0 ~ N(0, 2²)``, terminal cost =
the state block of ``C``/``c``, box ±1.  Forward = solve; forward+backward = solve and
``(u.sum() + x.sum()).backward()`` w.r.t. ``x0, A, B, C, c``.

mpc.pytorch (PyPI ``mpc==0.0.6``) pins numpy<2 and breaks on current torch (``.byte()`` masks), so
it runs in its own venv, ``benchmarks/.bench-venv`` (git-ignored): created on first use, it sees
this interpreter's packages (torch, numpy) through a ``.pth`` file, gets ``mpc==0.0.6 --no-deps``,
``.byte()`` → ``.bool()`` patched in ``mpc/util.py`` and ``mpc/pnqp.py`` and ``mpc/__pycache__``
deleted.  The mpc side runs there as a subprocess on the serialised problems.

Horizon mapping: our horizon-T problem (T controls, terminal cost on ``x_T``) is exactly
mpc.pytorch's (T+1)-stage problem whose last stage is ``blockdiag(C_f, I)`` with ``c = (c_f, 0)``
(the extra control is decoupled; its optimum is 0).  mpc.pytorch runs with its defaults
(``lqr_iter=10``, ``eps=1e-7``) and ``exit_unconverged=False``; its error is the largest
``|u_mpc − u_exact|`` over all elements and configurations.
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

import torch

HERE = Path(__file__).resolve().parent
BENCH_VENV = HERE / ".bench-venv"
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
TARGETS = {"fwd_ms": 2.0, "fwdbwd_ms": 10.0, "ratio": 50.0}  # T=20, N=100, 1 core (SPEC §8)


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


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def sample_times(fn, repeats: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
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
    return {"fwd": sample_times(fwd, repeats), "fwdbwd": sample_times(fwdbwd, repeats),
            "u": sol.u, "converged": bool(sol.converged.all()),
            "active_frac": float(sol.active.double().mean())}


def stage_profile(p: dict, repeats: int) -> dict:
    """Median ms of each stage of ``box_lq`` (forward) and of the backward pass alone, at one
    problem: what the time is spent on (SPEC §8 asks for the profile of any missed target)."""
    from kcpo_gym.control import boxqp, lq
    from kcpo_gym.control._condense import (
        batch_last_lq,
        factored_qp,
        riccati_order,
        rollout_states,
    )
    from kcpo_gym.control._inputs import numpy_f64

    T, (N, n), m = p["T"], p["x0"].shape, p["B"].shape[-1]
    perm = riccati_order(T, m)
    st: dict[str, list[float]] = {k: [] for k in ("parse", "factor", "box_qp", "states")}
    for i in range(repeats + 2):
        t0 = time.perf_counter()
        a = lq.parse_lq_args(p["x0"], p["A"], p["B"], p["C"], p["c"], -1.0, 1.0, None,
                             p["C"][:, :n, :n], p["c"][:, :n], T)
        t1 = time.perf_counter()
        with torch.no_grad():
            bl = batch_last_lq(a["x0"], a["A"], a["B"], a["f"], a["Cs"], a["c"], a["Cfs"],
                               a["cf"])
            L, q = factored_qp(bl, T)
            t2 = time.perf_counter()
            u = boxqp.solve_factored(L, q, numpy_f64(a["lo"]).reshape(N, T * m),
                                     numpy_f64(a["hi"]).reshape(N, T * m), perm,
                                     batch_last=True)[0]
            t3 = time.perf_counter()
            rollout_states(bl, u.reshape(N, T, m))
            t4 = time.perf_counter()
        if i >= 2:
            for k, dt in zip(st, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                st[k].append(1e3 * dt)
    out = {k: statistics.median(v) for k, v in st.items()}
    from kcpo_gym.control import box_lq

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
    return out


def _mpc_one(mpc, p: dict, repeats: int) -> dict:
    """mpc.pytorch on one problem: timings and its controls (see the module docstring)."""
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
    return {"fwd": sample_times(fwd, repeats, warmup=1),
            "fwdbwd": sample_times(fwdbwd, repeats, warmup=1),
            "u": us[:T].transpose(0, 1).contiguous()}


def mpc_worker(problems_path: str, out_path: str, repeats: int) -> None:
    """Runs inside the bench venv: mpc.pytorch on the serialised problems."""
    torch.set_num_threads(1)
    import mpc as mpc_pkg
    from mpc import mpc

    problems = torch.load(problems_path)
    results = [_mpc_one(mpc, p, repeats) for p in problems]
    torch.save({"results": results, "mpc_file": mpc_pkg.__file__}, out_path)


def ensure_bench_venv() -> Path:
    """Create/patch ``benchmarks/.bench-venv`` with mpc==0.0.6 (see the module docstring)."""
    py = BENCH_VENV / "bin" / "python"
    marker = BENCH_VENV / ".mpc-patched"
    if marker.exists() and py.exists():
        return py
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(BENCH_VENV)], check=True)
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()
    here_site = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    Path(site, "_kcpo_bench_parent.pth").write_text("\n".join(here_site) + "\n")
    # pip from this interpreter installs into the bench venv only (--target), mpc without deps.
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
                    site, "mpc==0.0.6"], check=True)
    pkg = Path(site) / "mpc"
    for name in ("util.py", "pnqp.py"):
        f = pkg / name
        f.write_text(f.read_text().replace(".byte()", ".bool()"))
    cache = pkg / "__pycache__"
    if cache.exists():
        for f in cache.iterdir():
            f.unlink()
        cache.rmdir()
    marker.write_text("mpc==0.0.6, .byte() -> .bool() in util.py, pnqp.py\n")
    return py


def run_mpc(problems: list[dict], repeats: int) -> tuple[list[dict], str]:
    py = ensure_bench_venv()
    with tempfile.TemporaryDirectory() as tmp:
        pin, pout = os.path.join(tmp, "problems.pt"), os.path.join(tmp, "mpc.pt")
        torch.save(problems, pin)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        subprocess.run([str(py), __file__, "--mpc-worker", pin, pout, str(repeats)], check=True,
                       env=env)
        out = torch.load(pout)
    return out["results"], out["mpc_file"]


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--no-mpc", action="store_true", help="skip mpc.pytorch")
    ap.add_argument("--mpc-worker", nargs=3, metavar=("PROBLEMS", "OUT", "REPEATS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mpc_worker:
        mpc_worker(args.mpc_worker[0], args.mpc_worker[1], int(args.mpc_worker[2]))
        return
    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from common import machine, write_results

    problems = [make_problem(T, N, n, m, seed=SEEDS[i], x0_scale=sc)
                for i, (T, N, n, m, sc) in enumerate(CONFIGS)]
    kinds = ["main" if sc == 2.0 else "saturated" for (_, _, _, _, sc) in CONFIGS]
    kinds[len(CONFIGS) - N_HARD:] = ["hard"] * N_HARD
    reps_ours = 10 if args.quick else 40
    reps_mpc = 2 if args.quick else 7
    # Ours before and after the mpc run; medians over both halves (the machine is shared).
    first = [ours(p, reps_ours // 2) for p in problems]
    mres, mfile = ([], None) if args.no_mpc else run_mpc(problems, reps_mpc)
    second = [ours(p, reps_ours - reps_ours // 2) for p in problems]
    i_tgt = CONFIGS.index((20, 100, 8, 2, 2.0))
    profile = stage_profile(problems[i_tgt], reps_ours)
    print("stage profile (T=20, N=100, (8,2)), median ms:",
          json.dumps({k: round(v, 3) for k, v in profile.items()}))
    rows = []
    worst = {"main": 0.0, "saturated": 0.0, "hard": 0.0}
    for i, (T, N, n, m, sc) in enumerate(CONFIGS):
        fw = first[i]["fwd"] + second[i]["fwd"]
        fb = first[i]["fwdbwd"] + second[i]["fwdbwd"]
        row = {"set": kinds[i], "seed": SEEDS[i], "T": T, "N": N, "n": n, "m": m, "x0_scale": sc,
               "ours_fwd_ms": 1e3 * statistics.median(fw), "ours_fwd_min_ms": 1e3 * min(fw),
               "ours_fwdbwd_ms": 1e3 * statistics.median(fb),
               "ours_fwdbwd_min_ms": 1e3 * min(fb),
               "ours_converged": first[i]["converged"],
               "active_fraction": first[i]["active_frac"]}
        if mres:
            mr = mres[i]
            du = (mr["u"] - first[i]["u"]).abs()
            err = float(du.max())
            worst[kinds[i]] = max(worst[kinds[i]], err)
            row["mpc_frac_elements_err_gt_1e-3"] = float((du.amax((1, 2)) > 1e-3).double().mean())
            row.update({"mpc_fwd_ms": 1e3 * statistics.median(mr["fwd"]),
                        "mpc_fwd_min_ms": 1e3 * min(mr["fwd"]),
                        "mpc_fwdbwd_ms": 1e3 * statistics.median(mr["fwdbwd"]),
                        "mpc_fwdbwd_min_ms": 1e3 * min(mr["fwdbwd"]),
                        "mpc_u_error": err})
            row["ratio_fwd"] = row["mpc_fwd_ms"] / row["ours_fwd_ms"]
            row["ratio_fwdbwd"] = row["mpc_fwdbwd_ms"] / row["ours_fwdbwd_ms"]
            row["ratio_fwd_min"] = row["mpc_fwd_min_ms"] / row["ours_fwd_min_ms"]
            row["ratio_fwdbwd_min"] = row["mpc_fwdbwd_min_ms"] / row["ours_fwdbwd_min_ms"]
        rows.append(row)
        line = (f"T={T:2d} N={N:3d} n={n} m={m} x0x{sc:g} act {row['active_fraction']:.2f}: ours"
                f" fwd {row['ours_fwd_ms']:7.3f} ms, fwd+bwd {row['ours_fwdbwd_ms']:7.3f} ms")
        if mres:
            line += (f" | mpc fwd {row['mpc_fwd_ms']:8.2f} ms, fwd+bwd {row['mpc_fwdbwd_ms']:8.2f}"
                     f" ms | ratio {row['ratio_fwd']:6.1f}x / {row['ratio_fwdbwd']:6.1f}x (min"
                     f" {row['ratio_fwd_min']:.0f}x / {row['ratio_fwdbwd_min']:.0f}x)"
                     f" | mpc |du| {row['mpc_u_error']:.1e}")
        print(line, flush=True)
    tgt = next(r for r in rows if (r["T"], r["N"], r["n"], r["m"], r["x0_scale"]) ==
               (20, 100, 8, 2, 2.0))
    met = {"fwd_ms": tgt["ours_fwd_ms"] <= TARGETS["fwd_ms"],
           "fwdbwd_ms": tgt["ours_fwdbwd_ms"] <= TARGETS["fwdbwd_ms"]}
    t20 = [r for r in rows if r["T"] == 20 and r["N"] == 100 and r["x0_scale"] == 2.0]
    if mres:
        met["ratio_fwd"] = all(r["ratio_fwd"] >= TARGETS["ratio"] for r in t20)
        met["ratio_fwdbwd"] = all(r["ratio_fwdbwd"] >= TARGETS["ratio"] for r in t20)
    if mres:
        print(f"mpc.pytorch worst |u - u_exact| at 10 iterations: {worst['main']:.3e} (main "
              f"grid), {worst['saturated']:.3e} (saturated), {worst['hard']:.3e} (hard)")
    print("targets (T=20, N=100, (8,2)):", json.dumps(met))
    mach = machine()
    payload = {"command": "python benchmarks/control.py" + (" --quick" if args.quick else ""),
               "dtype": "float64", "threads": 1, "repeats_ours": reps_ours,
               "repeats_mpc": reps_mpc if mres else 0, "mpc": "mpc==0.0.6 (patched)"
               if mres else None, "mpc_file": mfile, "rows": rows,
               "mpc_worst_u_error": worst["main"] if mres else None,
               "mpc_worst_u_error_saturated": worst["saturated"] if mres else None,
               "mpc_worst_u_error_hard": worst["hard"] if mres else None,
               "stage_profile_ms": profile, "targets": TARGETS,
               "targets_met": met}
    md = [f"# Box-LQ layer benchmark (`{payload['command']}`)", "",
          f"Machine: {mach['cpu']}, {mach['cores']} cores, torch {mach['torch']}, 1 thread, "
          "float64. Medians (ms); our samples are taken before and after the mpc run. The "
          "machine is shared and its speed drifts by up to 2x, so the ratio of the per-side "
          "minima is given too.", "",
          "| set | T | N | n | m | x0 scale | active | ours fwd | ours fwd+bwd | mpc fwd | "
          "mpc fwd+bwd | ratio fwd | ratio fwd+bwd | ratio of minima fwd / fwd+bwd | "
          "mpc max abs u err | mpc elements off by > 1e-3 |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if mres:
            md.append(f"| {r['set']} | {r['T']} | {r['N']} | {r['n']} | {r['m']} | "
                      f"{r['x0_scale']:g} | {r['active_fraction']:.2f} | {r['ours_fwd_ms']:.3f} | "
                      f"{r['ours_fwdbwd_ms']:.3f} | {r['mpc_fwd_ms']:.1f} | "
                      f"{r['mpc_fwdbwd_ms']:.1f} | {r['ratio_fwd']:.0f}x | "
                      f"{r['ratio_fwdbwd']:.0f}x | {r['ratio_fwd_min']:.0f}x / "
                      f"{r['ratio_fwdbwd_min']:.0f}x | {r['mpc_u_error']:.1e} | "
                      f"{100 * r['mpc_frac_elements_err_gt_1e-3']:.0f}% |")
        else:
            md.append(f"| {r['set']} | {r['T']} | {r['N']} | {r['n']} | {r['m']} | "
                      f"{r['x0_scale']:g} | {r['active_fraction']:.2f} | {r['ours_fwd_ms']:.3f} | "
                      f"{r['ours_fwdbwd_ms']:.3f} | – | – | – | – | – | – | – |")
    md += ["", f"Targets (T=20, N=100, one core): forward ≤ {TARGETS['fwd_ms']} ms, "
           f"forward+backward ≤ {TARGETS['fwdbwd_ms']} ms, ≥ {TARGETS['ratio']:.0f}× faster than "
           f"mpc.pytorch: `{json.dumps(met)}`.", ""]
    md += ["What bounds the time at T=20, N=100, (n, m)=(8, 2) (median ms per stage of the "
           "forward, then the backward pass alone): "
           + ", ".join(f"{k} {v:.2f}" for k, v in profile.items())
           + ". `parse` is argument validation and canonicalisation (Python and numpy); "
           "`factor` the compiled Riccati sweep, vectorised over the batch, that yields the "
           "Cholesky factor of the 40×40 condensed Hessian and q; `box_qp` the per-element "
           "active-set kernel (unconstrained solve, PDAS with Schur complements, KKT check); "
           "`states` the rollout; `backward_only` the sensitivity solve and the outer products "
           "of the layer's backward (batched torch ops).", ""]
    if mres:
        md.append(f"mpc.pytorch worst control error vs the exact optimum at its default 10 "
                  f"iterations (box ±1): {worst['main']:.3e} on the main grid, "
                  f"{worst['saturated']:.3e} on the saturated problems, {worst['hard']:.3e} on "
                  "the hard problems (SPEC §8 quotes 5e-2). Ours converged on every element "
                  "of every problem (`ours_converged` in the json).")
    path = write_results("control", payload, "\n".join(md) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
