"""Verification of dataset files: what a file claims, checked on any CPU.

:func:`verify_file` runs these checks on one file and returns a :class:`VerifyReport` (one
:class:`Check` per line of ``kcpo-gym datasets verify``):

* **format**: the file opens as a valid dataset (:func:`open_dataset`, every split read);
* **sha256**: when the manifest knows its dataset id and checksum, the published size and sha256
  (a copy that was generated locally is not expected to be byte-identical: ``checksum=False``);
* **labels**: every label certified at its own stored state. Each stored plan is re-solved,
  warm-started from itself, under the certificate the file records (its expert's ``tol``,
  ``max_iter``, ``decrease_tol`` or its absence, ...: the generator's recipe). A label whose
  ``converged`` flag is set must pass the certificate at the stored plan as it stands (the solve
  stops there, zero iterations) and its ``cost`` must lie within ``LABEL_RTOL·max(1, |J|)``
  (1e-4) of that solve's. Labels stored as unconverged are counted, not re-solved. The
  re-solve is the generator's own (the ``certify`` hook below: the Box-DDP expert for boxddp
  sets, the MPC's :func:`~kcpo_gym.experts.mpc.certified_plans` for the mpc family);
* **replay**: every stored step replays through the env's dynamics. Each plan's states are its
  controls' (``x[:, 0] = x_init``, ``x[:, t+1] = f(x[:, t], u[:, t])``), its controls lie in the
  sample's box (``u = u_plan[:, :T]`` where the plan is longer), and where a file stores
  consecutive steps of closed-loop episodes (the dense mpc sets) each visited state follows from
  the one before under the executed control (``x_{t+1} = f(x_t, u_exec)``; the generator's
  ``executed_controls`` hook rebuilds ``u_exec``: the plan's first control plus the seeded DART
  noise, clipped into the box). A state agrees when ``|x − f| <= REPLAY_TOL·max(1, |x|)`` per
  component (1e-9: one float64 step recomputed on another CPU or library differs by a few ulps;
  ``tests/stored_numbers.py`` measured at most 5.6e-16 absolute on the pymunk cart-pole);
* **regenerate** (``regenerate=True``, minutes for an mpc set): the generator, given the file's
  recorded recipe and ``created`` stamp, writes the dataset again; "bit for bit" when the bytes
  (or, under another kcpo-gym version, every array) are equal, else compared within the
  tolerances of :func:`compare_datasets` (a regeneration outside them fails):

  * metadata: ``dataset_id``, ``env_id``, ``horizon``, ``plan_horizon``, ``n_state``,
    ``n_ctrl``, ``seed``, ``expert`` and the split names and sample counts must be equal;
  * inputs ``x_init``, ``u_lower``, ``u_upper``, ``goal``: ``|a - b| <= INPUT_ATOL`` (1e-12);
  * ``episode`` and ``t``: equal; plans ``x``, ``u`` and ``u_plan``: ``|a - b| <= PLAN_ATOL``
    (1e-6); ``cost``: ``|a - b| <= COST_ATOL + COST_RTOL * |b|`` (1e-6 each); ``converged``:
    equal; ``iterations`` may differ (counted, not a failure).

Hooks: the labels and episode checks need the expert, which the data layer finds as it finds the
generator (:func:`kcpo_gym.data.registry.get_generator`, never importing the experts): the
generator callable's attribute ``certify(metadata, split) -> {"cost", "converged",
"iterations"}`` ([N] each: the re-solve of the ``split``'s stored plans, a dict of its arrays,
under the recorded recipe) and, for closed-loop data, ``executed_controls(metadata, split_name,
split) -> u_exec [N, m]``. A file whose generator has no ``certify`` hook (a generator from
elsewhere, whose plans need not follow an env's dynamics) is reported "not checked" there.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.core.files import sha256_file

from .dataset import Dataset, open_dataset
from .errors import DatasetFormatError, GeneratorUnavailableError
from .manifest import DatasetEntry, Manifest
from .registry import get_generator, get_manifest

__all__ = [
    "INPUT_ATOL",
    "PLAN_ATOL",
    "COST_ATOL",
    "COST_RTOL",
    "LABEL_RTOL",
    "REPLAY_TOL",
    "Check",
    "VerifyReport",
    "FileReport",
    "Comparison",
    "verify_file",
    "certify_labels",
    "replay_steps",
    "compare_datasets",
    "regenerate_and_compare",
]

INPUT_ATOL = 1e-12
PLAN_ATOL = 1e-6
COST_ATOL = 1e-6
COST_RTOL = 1e-6
#: A certified label's cost lies within this · max(1, |J|) of its re-solve.
LABEL_RTOL = 1e-4
#: One replayed dynamics step agrees within this · max(1, |x|) per state component.
REPLAY_TOL = 1e-9
#: Labels re-solved per call of the generator's ``certify`` hook (rows are independent).
CHUNK = 2000

_META_KEYS = ("dataset_id", "env_id", "horizon", "plan_horizon", "n_state", "n_ctrl", "seed",
              "expert")
_EXACT_FIELDS = ("converged", "episode", "t")


@dataclass
class Check:
    """One check of :func:`verify_file`: ``name`` (format, sha256, labels, replay,
    regenerate), ``status`` (``"ok"``, ``"failed"`` or ``"not checked"``), a one-line
    ``detail`` and the measured numbers in ``data``."""

    name: str
    status: str
    detail: str
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """False only for a failed check (one not run is not a failure)."""
        return self.status != "failed"

    def line(self) -> str:
        """The CLI's line: ``labels: OK (...)``, ``FAILED labels: ...``, ``... not checked``."""
        if self.status == "failed":
            return f"FAILED {self.name}: {self.detail}"
        word = "OK" if self.status == "ok" else "not checked"
        return f"{self.name}: {word} ({self.detail})"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "status": self.status, "ok": self.ok, "detail": self.detail,
                "data": self.data}


@dataclass
class VerifyReport:
    """Result of :func:`verify_file`: one :class:`Check` per check run, in order."""

    path: Path
    dataset_id: str | None = None
    results: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.results)

    @property
    def checks(self) -> list[str]:
        """The lines of the checks that passed or were not run."""
        return [c.line() for c in self.results if c.ok]

    @property
    def problems(self) -> list[str]:
        """The lines of the failed checks."""
        return [c.line() for c in self.results if not c.ok]

    def __getitem__(self, name: str) -> Check:
        for c in self.results:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "dataset_id": self.dataset_id, "ok": self.ok,
                "checks": [c.to_dict() for c in self.results]}


#: The former name of :class:`VerifyReport`.
FileReport = VerifyReport


@dataclass
class Comparison:
    """Result of :func:`compare_datasets` / :func:`regenerate_and_compare` (``identical``: the
    regenerated file's bytes equal the file's; ``identical_arrays``: every array does)."""

    problems: list[str] = field(default_factory=list)
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    iterations_differ: int = 0
    identical: bool = False
    identical_arrays: bool = False

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_file(
    path: str | os.PathLike[str],
    *,
    manifest: Manifest | str | os.PathLike[str] | None = None,
    checksum: bool = True,
    labels: bool = True,
    replay: bool = True,
    regenerate: bool = False,
    progress: bool | None = False,
) -> VerifyReport:
    """Check what the dataset file at ``path`` claims (module docstring): format, sha256
    (``checksum``), its labels' certificate (``labels``), its steps' replay (``replay``) and,
    with ``regenerate``, its regeneration from the recorded recipe. A check that cannot run
    after a failed format is left out."""
    p = Path(os.fspath(path))
    report = VerifyReport(path=p)
    try:
        ds = open_dataset(p).load_all()
    except (OSError, DatasetFormatError) as exc:
        report.results.append(Check("format", "failed", str(exc)))
        return report
    with ds:
        report.dataset_id = ds.dataset_id
        counts = ", ".join(f"{k}={v}" for k, v in ds.counts.items())
        report.results.append(Check(
            "format", "ok", f"format_version {ds.metadata['format_version']}; {counts}"))
        if checksum:
            report.results.append(_check_sha256(p, ds.dataset_id, manifest))
        if labels:
            report.results.append(certify_labels(ds))
        if replay:
            report.results.append(replay_steps(ds))
        if regenerate:
            report.results.append(_check_regenerate(ds, progress))
    return report


def _check_sha256(p: Path, dataset_id: str, manifest) -> Check:
    entry: DatasetEntry | None = get_manifest(manifest).entries.get(dataset_id)
    if entry is None:
        return Check("sha256", "not checked", f"{dataset_id!r} is not in the manifest")
    if entry.sha256 is None:
        return Check("sha256", "not checked", f"{dataset_id!r} is not published")
    size, digest = p.stat().st_size, sha256_file(p)
    if entry.size is not None and size != entry.size:
        return Check("sha256", "failed", f"size {size} bytes, the manifest says {entry.size}",
                     {"size": size})
    if digest != entry.sha256:
        return Check("sha256", "failed",
                     f"{digest} does not match the manifest ({entry.sha256})", {"sha256": digest})
    return Check("sha256", "ok", digest, {"sha256": digest})


def _hook(ds: Dataset, name: str) -> tuple[Any, str]:
    """The generator's hook ``name`` for ``ds`` (or None) and why there is none."""
    try:
        fn = get_generator(ds.dataset_id)
    except (GeneratorUnavailableError, ValueError) as exc:
        return None, str(exc)
    hook = getattr(fn, name, None)
    why = "" if hook is not None else \
        f"the generator of {ds.dataset_id!r} has no {name!r} hook"
    return hook, why


def _arrays(split) -> dict[str, np.ndarray]:
    return {k: np.asarray(split[k]) for k in split}


def certify_labels(ds: Dataset) -> Check:
    """The **labels** check of ``ds`` (module docstring): every label flagged ``converged``
    passes the recorded certificate at its stored plan, with its cost within
    ``LABEL_RTOL·max(1, |J|)`` of the re-solve warm-started there."""
    hook, why = _hook(ds, "certify")
    if hook is None:
        return Check("labels", "not checked", why)
    total = at_plan = unconverged = 0
    worst = 0.0
    problems: list[str] = []
    for split in ds.splits:
        s = _arrays(ds[split])
        claimed = s["converged"].astype(bool)
        rows = np.flatnonzero(claimed)  # the labels stored as unconverged claim no certificate
        N = s["cost"].shape[0]
        cost, iters = np.array(s["cost"]), np.zeros(N, dtype=np.int64)
        conv = np.zeros(N, dtype=bool)
        for start in range(0, rows.size, CHUNK):
            part = rows[start:start + CHUNK]
            out = hook(ds.metadata, {k: v[part] for k, v in s.items()})
            cost[part], conv[part] = np.asarray(out["cost"]), np.asarray(out["converged"])
            iters[part] = np.asarray(out["iterations"])
        holds = conv.astype(bool) & (iters == 0)
        J = s["cost"]
        gap = np.abs(J - cost) / np.maximum(1.0, np.abs(J))
        bad_cert = claimed & ~holds
        bad_cost = claimed & (gap > LABEL_RTOL)
        total += int(claimed.sum())
        at_plan += int((claimed & holds).sum())
        unconverged += int((~claimed).sum())
        if claimed.any():
            worst = max(worst, float(gap[claimed].max()))
        if bad_cert.any():
            i = int(np.flatnonzero(bad_cert)[0])
            problems.append(f"{split}: {int(bad_cert.sum())} label(s) fail the recorded "
                            f"certificate at the stored plan (first: sample {i}, "
                            f"{int(iters[i])} more iteration(s))")
        if bad_cost.any():
            i = int(np.flatnonzero(bad_cost)[0])
            problems.append(f"{split}: {int(bad_cost.sum())} label cost(s) off their re-solve "
                            f"by more than {LABEL_RTOL:g}·max(1, |J|) (sample {i}: J "
                            f"{J[i]:.6g}, re-solved {cost[i]:.6g})")
    data = {"labels": total, "certified_at_stored_plan": at_plan,
            "unconverged_not_checked": unconverged, "max_cost_gap": worst}
    params = ds.metadata.get("expert", {}).get("parameters", {})
    cert = f"tol {params.get('tol')}, decrease_tol {params.get('decrease_tol')}"
    # the re-solve is the package's one Box-DDP, whichever solver the recipe names
    cert += f"; made by {params.get('solver', 'the retired torch Box-DDP (no solver recorded)')}"
    if problems:
        return Check("labels", "failed", "; ".join(problems), data)
    extra = f"; {unconverged} stored as unconverged, not certified" if unconverged else ""
    return Check("labels", "ok", f"{at_plan} of {total} certified at the stored plan under the "
                 f"recorded certificate ({cert}); max |ΔJ|/max(1, |J|) {worst:.2g}{extra}", data)


def _step_error(x_next: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per-row worst ``|x − f| / max(1, |x|)`` over the state components."""
    return (np.abs(x_next - f) / np.maximum(1.0, np.abs(x_next))).max(axis=-1)


def replay_steps(ds: Dataset) -> Check:
    """The **replay** check of ``ds`` (module docstring): plans through the env's dynamics,
    controls in their boxes, and consecutive closed-loop steps under the executed controls."""
    from kcpo_gym.envs import system  # the env layer sits below data

    known, why = _hook(ds, "certify")  # a generator kcpo-gym knows: its plans are the env's
    if known is None:
        return Check("replay", "not checked", why)
    try:
        env_system = system(ds.env_id)
    except ValueError as exc:
        return Check("replay", "not checked", str(exc))
    hook, _ = _hook(ds, "executed_controls")
    T = ds.horizon
    worst_plan = worst_episode = 0.0
    plan_steps = episode_steps = 0
    problems: list[str] = []
    for split in ds.splits:
        s = _arrays(ds[split])
        x, u, lo, hi = s["x"], s["u"], s["u_lower"], s["u_upper"]
        err0 = _step_error(x[:, 0], s["x_init"])
        errs = [err0]
        for t in range(T):
            f = np.asarray(env_system.dynamics(x[:, t], u[:, t]), dtype=np.float64)
            errs.append(_step_error(x[:, t + 1], f))
        err = np.stack(errs, 1)  # [N, T+1]
        plan_steps += err.size
        worst_plan = max(worst_plan, float(err.max()) if err.size else 0.0)
        if (err > REPLAY_TOL).any():
            i, t = (int(v[0]) for v in np.nonzero(err > REPLAY_TOL))
            problems.append(f"{split}: {int((err > REPLAY_TOL).any(1).sum())} plan(s) do not "
                            f"replay (sample {i}, step {t}: {err[i, t]:.3g} > {REPLAY_TOL:g})")
        plans = [u] + ([s["u_plan"]] if "u_plan" in s else [])
        out = sum(int(((p < lo[:, None]) | (p > hi[:, None])).any(axis=(1, 2)).sum())
                  for p in plans)
        if out:
            problems.append(f"{split}: {out} plan(s) leave their box")
        if "u_plan" in s and not np.array_equal(u, s["u_plan"][:, :T]):
            problems.append(f"{split}: u is not u_plan[:, :T]")
        if hook is None or "episode" not in s or "t" not in s:
            continue
        u_exec = np.asarray(hook(ds.metadata, split, s), dtype=np.float64)
        index = {(int(e), int(t)): i for i, (e, t) in enumerate(zip(s["episode"], s["t"]))}
        pairs = [(i, index[(e, t + 1)]) for (e, t), i in index.items() if (e, t + 1) in index]
        if not pairs:
            continue
        a, b = (np.array(v) for v in zip(*pairs))
        f = np.asarray(env_system.dynamics(s["x_init"][a], u_exec[a]), dtype=np.float64)
        e = _step_error(s["x_init"][b], f)
        episode_steps += len(pairs)
        worst_episode = max(worst_episode, float(e.max()))
        if (e > REPLAY_TOL).any():
            k = int(np.flatnonzero(e > REPLAY_TOL)[0])
            problems.append(f"{split}: {int((e > REPLAY_TOL).sum())} visited state(s) do not "
                            f"follow from the step before (episode {int(s['episode'][a[k]])}, "
                            f"t {int(s['t'][a[k]])}: {e[k]:.3g} > {REPLAY_TOL:g})")
    data = {"plan_steps": plan_steps, "max_plan_error": worst_plan,
            "episode_steps": episode_steps, "max_episode_error": worst_episode}
    if problems:
        return Check("replay", "failed", "; ".join(problems), data)
    if episode_steps:
        episodes = (f"; {episode_steps} closed-loop steps x_(t+1) = f(x_t, u_exec), max "
                    f"{worst_episode:.2g}")
    elif hook is None:
        episodes = ""
    else:
        keep = ds.metadata.get("expert", {}).get("parameters", {}).get("keep")
        episodes = "; no consecutive closed-loop steps stored" + (
            f" (every {keep}th step kept)" if keep else "")
    return Check("replay", "ok", f"{plan_steps} plan states x_(t+1) = f(x_t, u_t), max "
                 f"|Δx|/max(1, |x|) {worst_plan:.2g} (tolerance {REPLAY_TOL:g}){episodes}", data)


def _check_regenerate(ds: Dataset, progress: bool | None) -> Check:
    try:
        cmp = regenerate_and_compare(ds, progress=progress)
    except GeneratorUnavailableError as exc:
        return Check("regenerate", "not checked", str(exc))
    worst = max(cmp.max_abs_diff.values(), default=0.0)
    data = {"identical": cmp.identical, "identical_arrays": cmp.identical_arrays,
            "max_abs_diff": worst, "iterations_differ": cmp.iterations_differ}
    if not cmp.ok:
        return Check("regenerate", "failed", "; ".join(cmp.problems), data)
    if cmp.identical:
        what = "bit for bit: the same sha256"
    elif cmp.identical_arrays:
        what = "bit for bit: every array equal (the root attributes differ)"
    else:
        what = (f"not bit for bit: within the tolerances, max |diff| {worst:.3g}, "
                f"{cmp.iterations_differ} iteration count(s) differ")
    return Check("regenerate", "ok", what, data)


def compare_datasets(actual: Dataset, expected: Dataset) -> Comparison:
    """Compare two datasets within the module's tolerances (``expected`` is the reference)."""
    out = Comparison()
    for key in _META_KEYS:
        a, b = actual.metadata.get(key), expected.metadata.get(key)
        if a != b:
            out.problems.append(f"metadata {key!r}: {a!r} != {b!r}")
    if actual.counts != expected.counts:
        out.problems.append(f"splits: {actual.counts} != {expected.counts}")
        return out
    same = True
    for split in expected.splits:
        sa, sb = actual[split], expected[split]
        if set(sa) != set(sb):
            out.problems.append(f"{split}: fields {sorted(sa)} != {sorted(sb)}")
            same = False
            continue
        for fld in sb:
            a, b = sa[fld], sb[fld]
            name = f"{split}/{fld}"
            if a.shape != b.shape:
                out.problems.append(f"{name}: shape {list(a.shape)} != {list(b.shape)}")
                same = False
                continue
            same = same and np.array_equal(a, b)
            if fld == "iterations":
                out.iterations_differ += int((a != b).sum())
                continue
            if fld in _EXACT_FIELDS:
                n = int((a != b).sum())
                if n:
                    out.problems.append(f"{name}: {n} sample(s) differ")
                continue
            diff = np.abs(a - b)
            worst = float(diff.max()) if diff.size else 0.0
            out.max_abs_diff[name] = worst
            if fld in ("x", "u", "u_plan"):
                bad = diff > PLAN_ATOL
                tol = f"atol {PLAN_ATOL:g}"
            elif fld == "cost":
                bad = diff > COST_ATOL + COST_RTOL * np.abs(b)
                tol = f"atol {COST_ATOL:g} + rtol {COST_RTOL:g}"
            else:
                bad = diff > INPUT_ATOL
                tol = f"atol {INPUT_ATOL:g}"
            if bad.any():
                out.problems.append(
                    f"{name}: {int(bad.sum())} value(s) outside {tol} (max |diff| {worst:.3g})"
                )
    out.identical_arrays = same and out.ok
    return out


def _accepts(fn: Any, name: str) -> bool:
    """Whether ``fn`` takes the keyword ``name`` (or ``**kwargs``)."""
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == name or p.kind is p.VAR_KEYWORD for p in params)


def regenerate_and_compare(
    dataset: Dataset | str | os.PathLike[str],
    *,
    workdir: str | os.PathLike[str] | None = None,
    progress: bool | None = False,
) -> Comparison:
    """Regenerate ``dataset`` (same id, hence same horizon and seed) with the generator hook,
    from the file's recorded recipe (its ``expert`` parameters, passed as ``parameters=``) and
    ``created`` stamp where the generator takes them, and compare it with the file.

    Raises :class:`kcpo_gym.data.GeneratorUnavailableError` when no generator exists. The
    regenerated file is written to a temporary directory (inside ``workdir`` if given) and deleted
    afterwards.
    """
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    fn = get_generator(ds.dataset_id)
    kwargs: dict[str, Any] = {}
    params = ds.metadata.get("expert", {}).get("parameters")
    if params is not None and _accepts(fn, "parameters"):
        kwargs["parameters"] = params
    if ds.metadata.get("created") is not None and _accepts(fn, "created"):
        kwargs["created"] = ds.metadata["created"]
    with tempfile.TemporaryDirectory(prefix="kcpo-gym-verify-", dir=workdir) as tmp:
        target = Path(tmp) / ds.path.name
        result = fn(ds.dataset_id, target, progress=progress, **kwargs)
        written = Path(os.fspath(result)) if result is not None else target
        fresh = open_dataset(written)
        try:
            out = compare_datasets(fresh, ds)
        finally:
            fresh.close()
        out.identical = out.ok and sha256_file(written) == sha256_file(ds.path)
    return out
