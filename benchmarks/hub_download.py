"""A download's time through the Hub on loopback (hf://, huggingface_hub) against the file://
remote, for the published T=20 sets (tests/hub/: the staged Hub folder).

    .venv/bin/python benchmarks/hub_download.py   # -> benchmarks/results/hub_download.json

Each of ``REPEATS`` rounds downloads every T=20 set into an empty cache, once per remote; the
median wall time per remote is recorded, with the machine (kcpo_gym.core.platform).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
REPEATS = 5


def main() -> None:
    from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub
    from huggingface_hub import constants

    import kcpo_gym.data as kd
    from kcpo_gym.core.files import write_json
    from kcpo_gym.core.platform import platform_info

    constants.HF_HUB_DISABLE_TELEMETRY = True
    ids = sorted(set(kd.list_datasets()) - set(kd.shipped_datasets()))
    sizes = sum(kd.get_entry(i).size for i in ids)
    times: dict[str, list[float]] = {"hf": [], "file": []}
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}) as hub:
        os.environ["HF_ENDPOINT"] = hub.url
        remotes = {"hf": f"hf://{DATASET_REPO}@{hub.commit('dataset', DATASET_REPO)}",
                   "file": (DATASETS_FIXTURE / "boxddp").as_uri()}
        for _ in range(REPEATS):
            for name, remote in remotes.items():
                with tempfile.TemporaryDirectory() as home:
                    os.environ["KCPO_GYM_HOME"] = home
                    t0 = time.perf_counter()
                    for i in ids:
                        kd.download(i, remote=remote, progress=False)
                    times[name].append(time.perf_counter() - t0)
    result = {
        "what": f"download of the {len(ids)} published T=20 sets ({sizes} bytes) into an empty "
                "cache, sha256 checked",
        "ids": ids, "repeats": REPEATS,
        "median_s": {k: statistics.median(v) for k, v in times.items()},
        "all_s": times, "machine": platform_info(),
    }
    out = write_json(ROOT / "benchmarks" / "results" / "hub_download.json", result)
    print(json.dumps(result["median_s"]), "->", out)


if __name__ == "__main__":
    main()
