"""The label contract of the published mpc datasets (SPEC §4b), measured label by label.

For every label of ``datasets/*_mpc-*.h5`` (all splits): how much L-BFGS-B inside the box, started
from the label's ``u_plan`` on the true H-step cost, lowers that cost, relative to
``max(1, |J|)`` (the one check, ``tests/mpc_support.descent_gain``). The contract is
``<= 1e-4``. Writes ``results/mpc_label_check.{json,md}``: per dataset and split the worst label
(split, sample, episode, t, J, the descent's J) and the count above the contract.

    OMP_NUM_THREADS=1 python benchmarks/mpc_label_check.py            # every label
    python benchmarks/mpc_label_check.py --train-sample 300           # 300 random train labels
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from common import RESULTS, machine, write_results  # noqa: E402
from mpc_support import CONTRACT, descent_gain  # noqa: E402

import kcpo_gym.data as kd  # noqa: E402
from kcpo_gym.experts.mpc import mpc_dataset_ids  # noqa: E402


def check_dataset(dataset_id: str, train_sample: int | None, seed: int = 0) -> dict:
    """Every label (or ``train_sample`` random train labels) of one dataset -> its record."""
    ds = kd.load(dataset_id)
    out: dict = {"dataset_id": dataset_id, "sha256": kd.get_entry(dataset_id).sha256,
                 "splits": {}}
    t0 = time.perf_counter()
    for split in ds.splits:
        s = ds[split]
        n = s.n_samples
        rows = np.arange(n)
        if split == "train" and train_sample is not None and train_sample < n:
            rows = np.sort(np.random.default_rng(seed).choice(n, train_sample, replace=False))
        goals = s["goal"] if "goal" in s else None
        results = [descent_gain(ds.env_id, s["x_init"][i], s["u_lower"][i], s["u_upper"][i],
                                s["u_plan"][i], None if goals is None else goals[i])
                   for i in rows]
        gains = np.array([r.gain for r in results])
        k = int(gains.argmax())
        i = int(rows[k])
        out["splits"][split] = {
            "checked": int(rows.size), "of": n,
            "above_contract": int((gains > CONTRACT).sum()),
            "above_1e-6": int((gains > 1e-6).sum()),
            "worst": {"gain": float(gains[k]), "sample": i, "episode": int(s["episode"][i]),
                      "t": int(s["t"][i]), "J": results[k].J,
                      "J_descent": results[k].J_descent},
            "median_gain": float(np.median(gains))}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    worst = max(out["splits"].items(), key=lambda kv: kv[1]["worst"]["gain"])
    out["worst"] = {"split": worst[0], **worst[1]["worst"]}
    return out


def markdown(records: list[dict], machine: dict) -> str:
    """The results table."""
    sampled = sorted({r.get("train_sample") for r in records} - {None})
    scope = "every label of every split" if not sampled else \
        ("every val/test/val_ood/test_ood label and, where the train row says so, "
         f"{', '.join(map(str, sampled))} random train labels (numpy default_rng(0))")
    lines = ["# mpc label check", "",
             f"Machine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']}.",
             "",
             "L-BFGS-B inside the box (scipy, float64, ftol 1e-12, gtol 1e-12), started from each "
             "label's `u_plan` on the true H-step cost (`tests/mpc_support.descent_gain`); gain "
             "= (J − J_descent) / max(1, |J|); SPEC §4b's contract is gain ≤ 1e-4. Checked: "
             f"{scope}, of the published v0 files (their pinned sha256).", "",
             "| dataset | split | checked | worst gain | sample | episode | t | J | J after "
             "descent | > 1e-4 | > 1e-6 |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for rec in records:
        for split, r in rec["splits"].items():
            w = r["worst"]
            lines.append(f"| {rec['dataset_id']} | {split} | {r['checked']}/{r['of']} | "
                         f"{w['gain']:.3g} | {w['sample']} | {w['episode']} | {w['t']} | "
                         f"{w['J']:.6g} | {w['J_descent']:.6g} | {r['above_contract']} | "
                         f"{r['above_1e-6']} |")
    lines += ["", "Worst label per dataset:", ""]
    for rec in records:
        w = rec["worst"]
        lines.append(f"- `{rec['dataset_id']}`: {w['gain']:.3g} ({w['split']} sample "
                     f"{w['sample']}, t = {w['t']}, J = {w['J']:.6g}); {rec['seconds']} s")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-sample", type=int, default=None,
                        help="check this many random train labels (default: all)")
    parser.add_argument("--datasets", nargs="*", default=None,
                        help="dataset ids (default: the four published mpc sets)")
    parser.add_argument("--keep", action="store_true",
                        help="keep the recorded results of the datasets not checked now")
    args = parser.parse_args(argv)
    ids = args.datasets or mpc_dataset_ids()
    kept = {}
    if args.keep and (RESULTS / "mpc_label_check.json").exists():
        old = json.loads((RESULTS / "mpc_label_check.json").read_text())
        kept = {r["dataset_id"]: r for r in old["datasets"] if r["dataset_id"] not in ids}
    records = []
    for dataset_id in ids:
        rec = check_dataset(dataset_id, args.train_sample)
        rec["train_sample"] = args.train_sample
        w = rec["worst"]
        print(f"{dataset_id}: worst {w['gain']:.3g} at {w['split']} sample {w['sample']} "
              f"(t={w['t']}, J={w['J']:.6g}), {rec['seconds']} s", flush=True)
        records.append(rec)
    order = mpc_dataset_ids()
    records = sorted([*kept.values(), *records],
                     key=lambda r: order.index(r["dataset_id"]) if r["dataset_id"] in order
                     else len(order))
    write_results("mpc_label_check", {"contract": CONTRACT, "datasets": records},
                  markdown(records, machine()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
