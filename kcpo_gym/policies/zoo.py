"""The zoo: pretrained policies, resolved like the datasets.

Ids and files
-------------
``<policy>/<env-short>-T<T>-v0`` (``kcpo/pendulum-T10-v0``): the policy trained by the default
protocol — :func:`~kcpo_gym.policies.make` with seed 0, :func:`~kcpo_gym.policies.fit` with seed 0
for 250 epochs on the env's ``<env-short>/boxddp-T<T>-v0`` dataset. Its checkpoint file is
``<policy>_<env-short>-T<T>-v0.safetensors``.

``kcpo_gym/_zoo/manifest.json`` (the repository's ``zoo`` links to ``kcpo_gym/_zoo``)::

    {"format": "kcpo-gym-zoo", "manifest_version": 1,
     "policies": {"<id>": {"file", "size", "sha256", "policy", "env_id", "horizon", "seed",
                           "epochs", "dataset_id", "dataset_sha256", "weights_dtype",
                           "compact_share", "compact_plan_difference",
                           "metrics": {"mse_test", "mse_test_ood", "max_violation", ...}}}}

Resolution of ``load_pretrained(name, env_id, horizon=10, train=False, remote=None)``
-----------------------------------------------------------------------------------
1. the cache ``$KCPO_GYM_HOME/zoo/<file>`` (``$KCPO_GYM_HOME`` read at call time, default
   ``~/.cache/kcpo-gym``);
2. the shipped ``kcpo_gym/_zoo/<file>``;
3. a remote (``remote=`` or ``$KCPO_GYM_REMOTE``, else the entry's Hub location when its commit
   is pinned): ``<remote>/<file>`` for ``http(s)://``/``file://`` (the data layer's
   :func:`kcpo_gym.data.download.fetch`), or for ``hf://<org>/<repo>@<commit>`` the entry's
   ``hub`` path in that model repo at that 40-hex commit (:func:`kcpo_gym.data.hub.hub_fetch`;
   a branch or tag is refused); downloaded into the cache, sha256-verified;
4. a locally trained copy ``$KCPO_GYM_HOME/zoo/trained/<file>``, and, if there is none and
   ``train=True``, training one there now.

Copies in 1–3 are used only when their size and sha256 match the manifest (a bad copy is skipped
with a warning). Ids the manifest does not list (other horizons, plug-ins) resolve through 4
only. :func:`build` trains ids by the protocol (``kcpo-gym zoo build``, on one torch thread);
with ``publish=DIR`` it writes the checkpoints and the manifest entries there. Rebuilding gives
the same weights. To keep the shipped files small, a weight is stored in two bytes (the ``int16``
encoding), else three (``int24``), where the plans on the test splits stay within
:data:`PLAN_TOLERANCE` of the float32 weights' plans (``compact_share``: the share of weights
stored so; ``compact_plan_difference``: the largest difference); loading gives exactly the
stored policy.
"""

from __future__ import annotations

import copy
import json
import os
import re
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from kcpo_gym.core.files import file_lock, sha256_file, write_json
from kcpo_gym.envs import canonical_env_id, system
from kcpo_gym.policies.base import BasePolicy, Policy

__all__ = ["DEFAULT_EPOCHS", "PLAN_TOLERANCE", "ZOO_ENVS", "ZooEntry", "ZooError", "build",
           "default_ids", "list_pretrained", "load_pretrained", "parse_zoo_id", "pin", "resolve",
           "stage", "zoo_id"]

FORMAT = "kcpo-gym-zoo"
MANIFEST_VERSION = 1
DEFAULT_EPOCHS = 250
DEFAULT_SEED = 0
#: A zoo checkpoint stores a weight in two (or three) bytes when the plans on the test splits
#: stay this close (max absolute difference) to the float32 weights' plans; else float32.
PLAN_TOLERANCE = 1e-3
#: The envs of the shipped zoo (the paper's four analytic envs).
ZOO_ENVS = ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
            "KCPO/DifferentialDrive-v0")
_ID = re.compile(r"(?P<policy>[A-Za-z0-9_.\-]+)/(?P<env>[a-z0-9\-]+)-T(?P<horizon>[1-9][0-9]*)"
                 r"-v(?P<version>0)")
_PACKAGE_DIR = Path(__file__).resolve().parent.parent


class ZooError(ValueError):
    """A zoo id that cannot be resolved, or a bad zoo manifest."""


class ZooEntry(NamedTuple):
    """A parsed zoo id."""

    policy: str
    env_id: str
    horizon: int

    @property
    def id(self) -> str:
        return zoo_id(self.policy, self.env_id, self.horizon)

    @property
    def file(self) -> str:
        return self.id.replace("/", "_") + ".safetensors"

    @property
    def dataset_id(self) -> str:
        from kcpo_gym.data.schema import format_dataset_id

        return format_dataset_id(system(self.env_id).short_name, self.horizon)


def zoo_id(policy: str, env_id: str, horizon: int = 10) -> str:
    """``"kcpo", "KCPO/Pendulum-v0", 10`` -> ``"kcpo/pendulum-T10-v0"``."""
    return f"{policy}/{system(env_id).short_name}-T{int(horizon)}-v0"


def parse_zoo_id(value: str) -> ZooEntry:
    """``"kcpo/pendulum-T10-v0"`` -> ``ZooEntry("kcpo", "KCPO/Pendulum-v0", 10)``."""
    m = _ID.fullmatch(value) if isinstance(value, str) else None
    if m is None:
        raise ZooError(f"bad zoo id {value!r}: expected '<policy>/<env>-T<horizon>-v0', e.g. "
                       f"'kcpo/pendulum-T10-v0'")
    return ZooEntry(m["policy"], canonical_env_id(m["env"]), int(m["horizon"]))


def default_ids(horizon: int = 10) -> list[str]:
    """The ids of the shipped zoo: every built-in policy on every env of :data:`ZOO_ENVS` at
    ``horizon``."""
    from kcpo_gym.policies.registry import BUILTIN_POLICIES

    return [zoo_id(p, e, horizon) for p in sorted(BUILTIN_POLICIES) for e in ZOO_ENVS]


# -- locations and manifest -------------------------------------------------------------------
def cache_dir() -> Path:
    """``$KCPO_GYM_HOME/zoo`` (read now)."""
    from kcpo_gym.data.registry import home_dir

    return home_dir() / "zoo"


def shipped_dir() -> Path:
    """The package's zoo folder ``kcpo_gym/_zoo`` (real files; the repository's ``zoo`` links
    to it)."""
    return _PACKAGE_DIR / "_zoo"


def read_manifest(path: str | os.PathLike[str] | None = None) -> dict[str, dict[str, Any]]:
    """The entries of a zoo manifest (default the shipped one; ``{}`` when there is none)."""
    path = shipped_dir() / "manifest.json" if path is None else Path(os.fspath(path))
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ZooError(f"{path}: unreadable zoo manifest ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ZooError(f"{path}: not a kcpo-gym zoo manifest")
    if doc.get("manifest_version") != MANIFEST_VERSION:
        raise ZooError(f"{path}: manifest_version {doc.get('manifest_version')!r} is not "
                       f"{MANIFEST_VERSION}; upgrade kcpo-gym")
    entries = doc.get("policies")
    if not isinstance(entries, dict):
        raise ZooError(f"{path}: 'policies' must be an object")
    for key, entry in entries.items():
        missing = [k for k in ("file", "size", "sha256") if k not in entry]
        if missing:
            raise ZooError(f"{path}: entry {key!r} lacks {', '.join(missing)}")
    return entries


def list_pretrained() -> list[str]:
    """The ids in the shipped zoo manifest, sorted."""
    return sorted(read_manifest())


def _good_copy(path: Path, entry: dict[str, Any]) -> str | None:
    """Why ``path`` is not the manifest's file (None when it is)."""
    size = path.stat().st_size
    if size != entry["size"]:
        return f"size {size} bytes, the manifest says {entry['size']}"
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        return f"sha256 {digest} does not match the manifest ({entry['sha256']})"
    return None


def _verified_load(path: Path, entry: dict[str, Any], source: str) -> Policy | None:
    from kcpo_gym.policies.checkpoint import load

    if not path.is_file():
        return None
    why = _good_copy(path, entry)
    if why is None:
        return load(path)
    warnings.warn(f"zoo: skipping the {source} copy {path}: {why}", RuntimeWarning,
                  stacklevel=3)
    return None


def load_pretrained(name: str, env_id: str, horizon: int = 10, train: bool = False,
                    remote: str | None = None, progress: bool | None = None) -> Policy:
    """The policy ``name`` trained on ``env_id`` by the default protocol, resolved as the module
    docstring says. ``ZooError`` listing the sources tried when none has it."""
    from kcpo_gym.data import hub
    from kcpo_gym.data.download import fetch, remote_url
    from kcpo_gym.data.registry import default_remote
    from kcpo_gym.policies.checkpoint import load
    from kcpo_gym.policies.registry import policy_class

    policy_class(name)  # ValueError listing the known names
    entry_id = ZooEntry(name, canonical_env_id(env_id), int(horizon))
    entry = read_manifest().get(entry_id.id)
    tried = []
    if entry is not None:
        for source, folder in (("cache", cache_dir()), ("shipped", shipped_dir())):
            policy = _verified_load(folder / entry["file"], entry, source)
            if policy is not None:
                return policy
            tried.append(f"{source} {folder / entry['file']}")
        remote = remote or default_remote()
        loc = _hub_location(entry_id, entry)
        if hub.is_hub_remote(remote) and not hub.parse_remote(remote).applies_to("model"):
            remote = None  # a dataset repo: the zoo's own Hub location, if pinned
        if not remote and loc.commit is not None:
            remote = f"{hub.SCHEME}models/{loc.repo}@{loc.commit}"
        if remote:
            target = cache_dir() / entry["file"]
            if hub.is_hub_remote(remote):
                where = hub.parse_remote(remote)
                commit = where.revision or (loc.commit if where.repo == loc.repo else None)
                if commit is None:
                    raise ZooError(f"remote {remote!r}: no commit for {entry_id.id!r} (the zoo "
                                   f"manifest pins none in {where.repo}); name one: "
                                   f"hf://{where.repo}@<40-hex commit>")
                hub.hub_fetch(where.repo, loc.path, commit, target, sha256=entry["sha256"],
                              size=entry["size"], repo_type="model", label=entry_id.id)
            else:
                fetch(remote_url(remote, entry["file"]), target, sha256=entry["sha256"],
                      size=entry["size"], progress=progress, desc=entry_id.id)
            return load(target)
        tried.append("remote (none: pass remote= or set $KCPO_GYM_REMOTE, e.g. "
                     "hf://<org>/<repo>@<commit>; the zoo manifest pins no Hub commit)")
    trained = cache_dir() / "trained" / entry_id.file
    if trained.is_file():
        return load(trained)
    tried.append(f"trained {trained}")
    if train:
        build([entry_id.id], epochs=DEFAULT_EPOCHS, progress=bool(progress))
        return load(trained)
    listed = "" if entry is not None else " (not in the zoo manifest)"
    raise ZooError(f"pretrained policy {entry_id.id!r}{listed} not found; tried: "
                   f"{'; '.join(tried)}; pass train=True to train it locally")


def _hub_location(entry_id: ZooEntry, entry: dict[str, Any]) -> Any:
    """The entry's Hub location: its ``hub`` block, else :data:`kcpo_gym.data.hub.ZOO_REPO` at
    ``<policy>/<env>-T<T>-v0/<file>``, unpinned."""
    from kcpo_gym.data import hub

    if entry.get("hub"):
        return hub.HubLocation.from_json(entry["hub"], f"zoo manifest: {entry_id.id}.hub")
    return hub.HubLocation(hub.ZOO_REPO, f"{entry_id.id}/{entry['file']}", None)


# -- the Hub: staging and pinning -------------------------------------------------------------
def stage(out_dir: str | os.PathLike[str], ids: Iterable[str] | None = None,
          board: str | os.PathLike[str] | None = None) -> list[Path]:
    """Write the Hub model repo folder ``out_dir``: each checkpoint (its bytes checked against
    the manifest) at its ``hub`` path with a model card ``README.md`` beside it, and the repo's
    card ``README.md``. The cards carry the zoo entry's imitation metrics and, when ``board``
    (a ``leaderboard.json``) has the (env, policy) row, its board metrics (mean and 95% CI over
    the board's seeds). Returns the paths written."""
    from kcpo_gym.core.files import atomic_path, write_text

    entries = read_manifest()
    ids = sorted(entries) if ids is None else list(ids)
    unknown = [i for i in ids if i not in entries]
    if unknown:
        raise ZooError(f"not in the zoo manifest: {', '.join(unknown)}")
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    if board is not None:
        doc = json.loads(Path(os.fspath(board)).read_text())
        rows = {(r["env_id"], r["policy"]): r for r in doc.get("rows", [])}
    out = Path(os.fspath(out_dir))
    written, cards = [], []
    for key in ids:
        entry, e = entries[key], parse_zoo_id(key)
        loc = _hub_location(e, entry)
        src = cache_dir() / entry["file"]
        src = src if src.is_file() and _good_copy(src, entry) is None else shipped_dir() / entry[
            "file"]
        why = _good_copy(src, entry) if src.is_file() else f"{src}: missing"
        if why is not None:
            raise ZooError(f"{key}: no verified copy to stage ({why})")
        with atomic_path(out / loc.path) as tmp:
            tmp.write_bytes(src.read_bytes())
        written.append(out / loc.path)
        row = rows.get((entry["env_id"], entry["policy"]))
        text = _model_card(key, entry, loc, row, board)
        written.append(write_text(out / Path(loc.path).parent / "README.md", text))
        cards.append((key, entry, loc, row))
    written.append(write_text(out / "README.md", _zoo_card(cards)))
    return written


_BOARD_METRICS = ("closed_loop_score_test", "closed_loop_score_ood", "success_test",
                  "success_ood", "mse_test", "mse_test_ood")


def _eval_results(key: str, entry: dict[str, Any], row: dict[str, Any] | None) -> list[Any]:
    from huggingface_hub import EvalResult

    out = []
    for name in ("mse_test", "mse_test_ood", "max_violation"):
        value = entry.get("metrics", {}).get(name)
        if isinstance(value, (int, float)):
            out.append(EvalResult(task_type="robotics", task_name="imitation of the Box-DDP expert",
                                  dataset_type="kcpo-gym", dataset_name=entry["dataset_id"],
                                  metric_type=name, metric_value=float(value),
                                  metric_name=f"{name} (this checkpoint)"))
    for name in _BOARD_METRICS:
        m = (row or {}).get("metrics", {}).get(name) or {}
        if isinstance(m.get("mean"), (int, float)):
            out.append(EvalResult(task_type="robotics", task_name="kcpo-gym leaderboard",
                                  dataset_type="kcpo-gym", dataset_name=entry["dataset_id"],
                                  metric_type=name, metric_value=float(m["mean"]),
                                  metric_name=f"{name} (board mean over {m.get('n')} seeds)"))
    return out


def _model_card(key: str, entry: dict[str, Any], loc: Any, row: dict[str, Any] | None,
                board: Any) -> str:
    from huggingface_hub import ModelCardData

    from kcpo_gym.data.hub import LICENSE, yaml_card

    data = ModelCardData(license=LICENSE, library_name="kcpo-gym", model_name=key,
                         tags=["kcpo-gym", "robotics", "imitation-learning", "box-constraints",
                               entry["policy"]],
                         datasets=[entry["dataset_id"]],
                         eval_results=_eval_results(key, entry, row))
    meta = {**data.to_dict(), "kcpo_gym": {k: v for k, v in entry.items() if k != "hub"}}
    lines = [f"| {k} | {v:.6g} |" for k, v in entry.get("metrics", {}).items()
             if isinstance(v, (int, float))]
    board_lines = []
    for name in _BOARD_METRICS:
        m = (row or {}).get("metrics", {}).get(name) or {}
        if isinstance(m.get("mean"), (int, float)):
            lo, hi = (m.get("ci95") or [float("nan")] * 2)[:2]
            board_lines.append(f"| {name} | {m['mean']:.4g} | [{lo:.4g}, {hi:.4g}] | "
                               f"{m.get('n')} |")
    board_part = ""
    if board_lines:
        board_part = "\n".join([
            "", "## Board metrics", "",
            "The published board's row for this (env, policy), over its seeds (this checkpoint "
            "is seed 0 of the same protocol):", "",
            "| metric | mean | 95% CI | n |", "|---|---|---|---|", *board_lines])
    body = f"""
# {key}

The `{entry['policy']}` policy of [kcpo-gym](https://pypi.org/project/kcpo-gym/) trained on
`{entry['dataset_id']}` (env `{entry['env_id']}`, horizon {entry['horizon']}, seed
{entry['seed']}, {entry['epochs']} epochs): one safetensors checkpoint (`{Path(loc.path).name}`,
sha256 `{entry['sha256']}`). Its plans stay inside any box given at call time.

## Metrics of this checkpoint

| metric | value |
|---|---|
{chr(10).join(lines)}
{board_part}

## How to load

```python
from kcpo_gym import policies
p = policies.load_pretrained("{entry['policy']}", "{entry['env_id']}", horizon={entry['horizon']},
                             remote="hf://{loc.repo}@<commit>")
```

`<commit>` is the 40-hex commit that kcpo-gym's zoo manifest pins; kcpo-gym checks the sha256.
"""
    return yaml_card(meta, body)


def _zoo_card(cards: list[tuple[str, dict[str, Any], Any, dict[str, Any] | None]]) -> str:
    from huggingface_hub import ModelCardData

    from kcpo_gym.data.hub import LICENSE, yaml_card

    results = [r for key, entry, _, row in cards for r in _eval_results(key, entry, row)]
    data = ModelCardData(license=LICENSE, library_name="kcpo-gym", model_name="kcpo-gym zoo",
                         tags=["kcpo-gym", "robotics", "imitation-learning", "box-constraints"],
                         datasets=sorted({e["dataset_id"] for _, e, _, _ in cards}),
                         eval_results=results or None)
    table = ["| id | checkpoint | bytes | sha256 |", "|---|---|---|---|"]
    table += [f"| `{k}` | `{loc.path}` | {e['size']} | `{e['sha256']}` |" for k, e, loc, _ in cards]
    body = f"""
# kcpo-gym zoo

Pretrained policies of [kcpo-gym](https://pypi.org/project/kcpo-gym/), one folder per
checkpoint with its own model card.

{chr(10).join(table)}

Load one with `kcpo_gym.policies.load_pretrained(name, env, remote="hf://<org>/<repo>@<commit>")`.
"""
    return yaml_card(data.to_dict(), body)


def pin(commit: str, repo: str | None = None, manifest: str | os.PathLike[str] | None = None,
        check: bool = True) -> tuple[str, list[str]]:
    """Write ``commit`` into the ``hub`` block of the zoo manifest's entries of ``repo`` (after
    checking, unless ``check`` is false, the files at that commit through the Hub's revision
    API). Returns the repo and the ids pinned."""
    from kcpo_gym.data.hub import check_pinned_files, pin_entries

    path = shipped_dir() / "manifest.json" if manifest is None else Path(os.fspath(manifest))
    with file_lock(path):
        entries = read_manifest(path)
        new, repo, pinned = pin_entries(entries, commit, repo)
        if check:
            check_pinned_files(repo, commit, {new[i]["hub"]["path"]: (new[i]["sha256"],
                                                                       new[i]["size"])
                                              for i in pinned}, repo_type="model")
        write_json(path, {"format": FORMAT, "manifest_version": MANIFEST_VERSION,
                          "policies": dict(sorted(new.items()))})
    return repo, pinned


# -- building ---------------------------------------------------------------------------------
def _train(entry: ZooEntry, epochs: int, progress: bool) -> tuple[Policy, Any, list[dict]]:
    from kcpo_gym.data import load as load_dataset
    from kcpo_gym.policies.registry import make
    from kcpo_gym.policies.training import fit

    dataset = load_dataset(entry.dataset_id)
    policy = make(entry.policy, entry.env_id, entry.horizon, seed=DEFAULT_SEED)
    history = fit(policy, dataset, epochs=epochs, seed=DEFAULT_SEED, progress=progress)
    return policy, dataset, history


def _storage(policy: Policy, dataset: Any) -> tuple[dict[str, str], float]:
    """How to store each weight: greedily, largest first, in two bytes (the ``int16``
    encoding of :mod:`~kcpo_gym.policies.checkpoint`), else three (``int24``), when that, with
    the weights already chosen, keeps every plan on the test splits within
    :data:`PLAN_TOLERANCE` of the float32 weights' plans; float32 otherwise. Returns
    ``{weight: encoding}`` and the largest plan difference of that choice."""
    from kcpo_gym.data.imitation import plan_split
    from kcpo_gym.policies.checkpoint import stored_value

    splits = [dataset[s] for s in ("test", "test_ood")]
    reference = [plan_split(policy, s) for s in splits]
    state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    trial = copy.deepcopy(policy)
    chosen: dict[str, torch.Tensor] = {}
    encodings: dict[str, str] = {}
    worst = 0.0
    floating = [k for k, v in state.items() if v.is_floating_point()]
    for key in sorted(floating, key=lambda k: (-state[k].numel(), k)):
        for encoding in ("int16", "int24"):
            candidate = stored_value(state[key], encoding)
            trial.load_state_dict({**state, **chosen, key: candidate})
            diff = max(float(np.max(np.abs(plan_split(trial, s) - r)))
                       for s, r in zip(splits, reference))
            if diff <= PLAN_TOLERANCE:
                chosen[key], encodings[key] = candidate, encoding
                worst = max(worst, diff)
                break
    return {k: encodings.get(k, "float32") for k in state}, worst


def build(ids: Iterable[str], epochs: int = DEFAULT_EPOCHS,
          publish: str | os.PathLike[str] | None = None, progress: bool = True,
          ) -> dict[str, dict[str, Any]]:
    """Train zoo ids by the default protocol and write their checkpoints.

    Without ``publish`` each goes to the local cache (``$KCPO_GYM_HOME/zoo/trained/<file>``,
    where :func:`load_pretrained` finds it); with ``publish=DIR`` to ``DIR/<file>``, and its
    entry (size, sha256, dataset, metrics) is merged into ``DIR/manifest.json``. Returns the
    entries built.
    """
    from kcpo_gym.policies.registry import policy_class

    entries = [parse_zoo_id(i) for i in ids]
    for e in entries:
        policy_class(e.policy)  # unknown names fail before any training
    out_dir = Path(os.fspath(publish)) if publish is not None else cache_dir() / "trained"
    built: dict[str, dict[str, Any]] = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same floating-point sums on any core count
    try:
        for e in entries:
            built[e.id] = _build_one(e, epochs, out_dir, publish is not None, progress)
    finally:
        torch.set_num_threads(threads)
    return built


def _build_one(e: ZooEntry, epochs: int, out_dir: Path, publish: bool,
               progress: bool) -> dict[str, Any]:
    """Train one id, write its checkpoint, return its manifest entry (merged into the manifest
    of ``out_dir`` when publishing)."""
    from kcpo_gym.data.imitation import imitation_metrics

    policy, dataset, history = _train(e, epochs, progress)
    metrics = imitation_metrics(policy, dataset)
    dtypes, plan_diff = _storage(policy, dataset)
    path = policy.save(out_dir / e.file, weights_dtype=dtypes)
    kinds = sorted(set(dtypes.values()))
    stored = kinds[0] if len(kinds) == 1 else "mixed"
    sizes = {k: v.numel() for k, v in policy.state_dict().items()}
    last = history[-1] if history else {}
    entry = {
        "file": e.file, "size": path.stat().st_size, "sha256": sha256_file(path),
        "policy": e.policy, "env_id": e.env_id, "horizon": e.horizon, "seed": DEFAULT_SEED,
        "epochs": epochs, "dataset_id": e.dataset_id,
        "dataset_sha256": sha256_file(dataset.path), "weights_dtype": stored,
        "compact_share": sum(sizes[k] for k, d in dtypes.items() if d != "float32")
        / sum(sizes.values()),
        "compact_plan_difference": plan_diff,
        "metrics": {**metrics, "val_mse": last.get("val_mse"),
                    "val_ood_mse": last.get("val_ood_mse"),
                    "train_seconds": sum(h["seconds"] for h in history)},
    }
    if publish:
        _merge_manifest(out_dir / "manifest.json", {e.id: entry})
    return entry


def _merge_manifest(path: Path, new: dict[str, dict[str, Any]]) -> None:
    with file_lock(path):
        entries = read_manifest(path)
        entries.update(new)
        write_json(path, {"format": FORMAT, "manifest_version": MANIFEST_VERSION,
                          "policies": dict(sorted(entries.items()))})


# -- any policy from a string -----------------------------------------------------------------
def resolve(spec: str, env_id: str, seed: int = 0) -> BasePolicy:
    """A policy from a name, for acting in ``env_id``: ``"controller"`` (the env's feedback
    controller), ``"random"`` (seeded by ``seed``), ``"expert"`` (Box-DDP, T=10), a zoo name such
    as ``"kcpo"`` (:func:`load_pretrained` at T=10), a zoo id (``"kcpo/pendulum-T20-v0"``), or a
    checkpoint path. ``ValueError`` for anything else, or a checkpoint of an env whose state and
    control dimensions differ."""
    from kcpo_gym.policies.checkpoint import load
    from kcpo_gym.policies.reference import ExpertPolicy, FeedbackController, RandomPolicy
    from kcpo_gym.policies.registry import list_policies

    env_id = canonical_env_id(env_id)
    if spec == "controller":
        return FeedbackController(env_id)
    if spec == "random":
        return RandomPolicy(env_id, seed)
    if spec == "expert":
        return ExpertPolicy(env_id)
    if spec in list_policies():
        return load_pretrained(spec, env_id)
    if _ID.fullmatch(spec):
        e = parse_zoo_id(spec)
        if e.env_id != env_id:
            raise ValueError(f"policy {spec!r} is for {e.env_id}, not {env_id}")
        return load_pretrained(e.policy, e.env_id, e.horizon)
    if Path(spec).is_file():
        policy = load(spec)
        try:
            policy.check_env(env_id)
        except ValueError as exc:
            raise ValueError(f"{spec}: {exc}") from None
        return policy
    raise ValueError(f"policy {spec!r}: expected controller, random, expert, a zoo name "
                     f"({', '.join(list_policies())}), a zoo id or a checkpoint file")
