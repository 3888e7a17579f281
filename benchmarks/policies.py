"""Policy benchmark (the paper's Fig. 6 on this machine): inference and training time of the four
learned policies.

    python benchmarks/policies.py            # writes benchmarks/results/policies.{md,json}
    python benchmarks/policies.py --quick    # fewer repeats (smoke run)

For T ∈ {10, 20}, on the cart-pole swing-up expert dataset of that horizon (as the paper), with
one torch thread and the paper's architectures:

* inference: one ``plan`` (no gradient) on the 100-sample ``test`` split, median of repeats;
* training epoch: ``policies.fit``'s inner loop — 1000 ``train`` samples in shuffled batches of
  100, ``loss``, ``backward``, AdamW step (10 steps) — median over epochs (validation excluded).

Targets: KCPO inference at T=20 ≤ 2× ReflexNet's in the same run; a KCPO epoch ≤ 0.15 s at T=20
and ≤ 0.08 s at T=10. The paper's code on this machine: 0.75 s KCPO inference at T=20, 9.2 s and
2.7 s per KCPO epoch (T=20, T=10).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, median_time, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("kcpo", "rnn", "reflexnet", "riccatinet")
HORIZONS = (10, 20)
ENV = "cartpole-swingup"
TARGETS = {"kcpo_vs_reflexnet_inference_T20": 2.0, "kcpo_epoch_s_T20": 0.15,
           "kcpo_epoch_s_T10": 0.08}
PAPER_CODE = {"kcpo_inference_s_T20": 0.75, "kcpo_epoch_s_T20": 9.2, "kcpo_epoch_s_T10": 2.7}


def epoch_seconds(policy, train: dict, epochs: int, batch_size: int = 100) -> float:
    """Median wall time of one training epoch (shuffle, loss, backward, AdamW step)."""
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-2, fused=True)
    generator = torch.Generator().manual_seed(0)
    n = train["x_init"].shape[0]
    times = []
    for i in range(epochs + 1):
        start = time.perf_counter()
        order = torch.randperm(n, generator=generator)
        for first in range(0, n, batch_size):
            batch = {k: v[order[first:first + batch_size]] for k, v in train.items()}
            loss = policy.loss(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        if i:  # the first epoch warms up
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def run(quick: bool) -> dict:
    from kcpo_gym import policies
    from kcpo_gym.data import load
    from kcpo_gym.policies.training import split_tensors

    torch.set_num_threads(1)
    rows = []
    # the T=20 sets are published, not shipped: the repository's remote/ serves them
    remote = os.environ.get("KCPO_GYM_REMOTE") or (ROOT / "remote").as_uri()
    for T in HORIZONS:
        dataset = load(f"{ENV}/boxddp-T{T}-v0", remote=remote, progress=False)
        train, test = split_tensors(dataset["train"]), split_tensors(dataset["test"])
        for name in POLICIES:
            p = policies.make(name, ENV, horizon=T, seed=0)

            def infer(p=p, test=test):
                with torch.no_grad():
                    p.plan(test["x_init"], test["u_lower"], test["u_upper"])

            inference = median_time(infer, repeats=7 if quick else 31, warmup=3)
            epoch = epoch_seconds(p, train, epochs=2 if quick else (5 if name == "rnn" else 9))
            rows.append({"policy": name, "horizon": T, "inference_ms": 1e3 * inference,
                         "epoch_s": epoch})
            print(f"T={T:2d} {name:10s} inference {1e3 * inference:8.2f} ms   epoch "
                  f"{epoch:7.3f} s", flush=True)
    get = {(r["policy"], r["horizon"]): r for r in rows}
    checks = {
        "kcpo_vs_reflexnet_inference_T20": get["kcpo", 20]["inference_ms"]
        / get["reflexnet", 20]["inference_ms"],
        "kcpo_epoch_s_T20": get["kcpo", 20]["epoch_s"],
        "kcpo_epoch_s_T10": get["kcpo", 10]["epoch_s"],
    }
    return {"env": ENV, "rows": rows, "checks": checks, "targets": TARGETS,
            "paper_code_here": PAPER_CODE, "quick": quick}


def markdown(result: dict, mach: dict) -> str:
    lines = ["# policies benchmark", "",
             f"Machine: {mach['cpu']}, {mach['cores']} cores, torch {mach['torch']} (one torch "
             f"thread). Env: {result['env']} (its boxddp-T10/T20 datasets); paper "
             "architectures; medians.", "",
             "| policy | T | inference, 100 samples (ms) | training epoch, 1000 samples (s) |",
             "|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['policy']} | {r['horizon']} | {r['inference_ms']:.2f} | "
                     f"{r['epoch_s']:.3f} |")
    c, t, paper = result["checks"], result["targets"], result["paper_code_here"]
    kcpo20 = next(r for r in result["rows"] if r["policy"] == "kcpo" and r["horizon"] == 20)

    def verdict(key: str) -> str:
        return f"target ≤ {t[key]:g}: " + ("met" if c[key] <= t[key] else "NOT met")

    ratio = "kcpo_vs_reflexnet_inference_T20"
    lines += ["", "Targets:",
              f"- KCPO inference at T=20 / ReflexNet's: {c[ratio]:.2f}× ({verdict(ratio)}); "
              f"{kcpo20['inference_ms']:.2f} ms vs the paper's code here "
              f"{1e3 * paper['kcpo_inference_s_T20']:.0f} ms.",
              f"- KCPO epoch at T=20: {c['kcpo_epoch_s_T20']:.3f} s "
              f"({verdict('kcpo_epoch_s_T20')}; the paper's code here "
              f"{paper['kcpo_epoch_s_T20']:g} s).",
              f"- KCPO epoch at T=10: {c['kcpo_epoch_s_T10']:.3f} s "
              f"({verdict('kcpo_epoch_s_T10')}; the paper's code here "
              f"{paper['kcpo_epoch_s_T10']:g} s).", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    result = run(args.quick)
    mach = machine()
    path = write_results("policies", result, markdown(result, mach))
    print(markdown(result, mach))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
