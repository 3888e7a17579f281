"""Leaderboard tracks: small declared objects, scored by one ``evaluate(policy, context)``.

After dm_control's ``@SUITE.add``: a track says *what* is measured (which splits, boxes, envs,
episodes); :mod:`kcpo_gym.leaderboard.metrics` says *how* (the metric definitions), and the
protocol (:mod:`kcpo_gym.leaderboard.protocol`) runs every track of a sweep on every trained
policy. Tracks are registered in :data:`TRACKS` by name; a sweep names the tracks it runs.

* ``imitation`` — :class:`ImitationTrack`: ``mse_test``, ``mse_test_ood``, ``max_violation``.
* ``ood_curve`` — :class:`OODCurveTrack`: the imitation MSE on the test states under boxes
  ``s × (in-dist box)`` for ``s ∈ {1.0, 0.8, 0.6, 0.5, 0.4, 0.3}`` and two asymmetric boxes (the
  lower bound shrunk to 25%, then the upper), against the labels of the expert that made the
  run's data, stored as a dataset (:func:`~kcpo_gym.experts.ood_curve.family_ood_curve_id`:
  ``<env>/oodcurve-T<T>-v0`` for the Box-DDP data, ``<env>/oodcurve-H<H>-T<T>-v0`` for the
  H-step MPC's; the curve's id and sha256 are part of the run identity).
* ``closed_loop`` — :class:`ClosedLoopTrack`: ``closed_loop_cost_{test,ood}``, the D4RL-style
  ``closed_loop_score_{test,ood}`` = 100·(J_0 − J_policy)/(J_0 − J_ref), J_0 = min(J_random,
  J_zero) (:func:`~.references.closed_loop_score`: ``null`` with a reason when an episode
  diverged or J_0 − J_ref < 5% of |J_0|), ``closed_loop_vs_expert_{test,ood}`` =
  J_policy / J_expert, and ``success_{test,ood}`` (:func:`~.references.success`).
* ``closed_loop_curve`` — :class:`ClosedLoopCurveTrack`: the closed-loop OOD curve, episodes
  from the test starts under ``s × (in-dist box)`` for every scale of the OOD curve, stored per
  episode; success and relative cost per scale against the data's expert there.
  With the protocol's ``curve_scales``, the boxes are the symmetric ``s ×`` boxes of those
  scales (:func:`~.references.curve_boxes`), at least 20 episodes each.
* ``closed_loop_families`` — :class:`ClosedLoopFamiliesTrack`: closed-loop episodes under each
  of the protocol's box families (:mod:`kcpo_gym.envs.box_families`), ``family_episodes``
  episodes from the test starts (cycled), boxes drawn from ``family_seed`` and recorded
  (``closed_loop_families``: ``[{"family", "lower" [n][m], "upper" [n][m], "cost" [n],
  "success" [n]}]``); ``success_family_<f>``, ``rel_cost_{median,iqm}_family_<f>`` (``<f>``:
  :func:`family_tag`) against the data's expert on the same starts and boxes
  (:func:`~.references.box_references`; null with the reason where the expert fails).
* ``timing`` — :class:`TimingTrack`: ``inference_ms``, the median time of one ``plan`` on the
  whole test split; ``step_ms``, the median time of one closed-loop control step at batch
  1; and ``expert_step_ms``, the same for the data's expert, measured in the same process right
  after the policy's, under the same thread settings (the board's MPC timing is their median).
* ``mismatch`` — :class:`MismatchTrack`: the closed-loop track run in another env with the same
  state and control (a physics-engine twin), ``mismatch_*`` metrics; it applies only to envs
  that have a twin (``twins``).
"""

from __future__ import annotations

import statistics
import time
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from kcpo_gym.leaderboard import metrics
from kcpo_gym.leaderboard.references import (
    box_references,
    closed_loop_score,
    curve_boxes,
    curve_episodes,
    cycled_starts,
    episode_record,
    expert_policy,
    family_boxes,
    references,
    vs_expert,
)

__all__ = ["TRACKS", "ClosedLoopCurveTrack", "ClosedLoopFamiliesTrack", "ClosedLoopTrack",
           "EvalContext", "ImitationTrack", "MismatchTrack", "OODCurveTrack", "TimingTrack",
           "Track", "closed_loop_scores", "family_relative_costs", "family_summary",
           "family_tag"]


@dataclass
class EvalContext:
    """What a track may read: the run's env, horizon and dataset (loaded), and the OOD-curve
    dataset of its data family (loaded by the run, whose identity records its bytes; None:
    loaded by the track), and the protocol's box families (their episodes and draw seed) and
    closed-loop curve scales (None: the default boxes)."""

    env_id: str
    horizon: int
    dataset: Any
    ood_curve: Any = None
    families: tuple[str, ...] = ()
    family_episodes: int = 40
    family_seed: int = 0
    curve_scales: tuple[float, ...] | None = None


class Track(ABC):
    """A leaderboard track: ``name`` and :meth:`evaluate` -> ``{metric: value}``."""

    name: str = "track"

    def applies_to(self, env_id: str) -> bool:  # noqa: ARG002 - most tracks apply everywhere
        """Whether this track scores runs of ``env_id``."""
        return True

    @abstractmethod
    def evaluate(self, policy: Any, context: EvalContext) -> dict[str, Any]:
        """The track's metrics for a trained policy."""


@dataclass(frozen=True)
class ImitationTrack(Track):
    """Imitation MSE on the test splits and the largest bound violation of the plans."""

    splits: tuple[str, ...] = ("test", "test_ood")
    name: str = "imitation"

    def evaluate(self, policy, context):
        return metrics.imitation_metrics(policy, context.dataset, self.splits)


@dataclass(frozen=True)
class OODCurveTrack(Track):
    """Imitation MSE as the box shrinks (and turns asymmetric), against expert labels."""

    name: str = "ood_curve"

    def evaluate(self, policy, context):
        from kcpo_gym.data import load
        from kcpo_gym.experts.ood_curve import family_ood_curve_id, ood_curve_boxes

        curve_ds = context.ood_curve
        if curve_ds is None:
            curve_ds = load(family_ood_curve_id(context.dataset.dataset_id), generate=True)
        s = curve_ds["test"]
        u = metrics.plan_split(policy, s)
        points, worst = [], 0.0
        for box in ood_curve_boxes(context.env_id):
            rows = (np.all(s["u_lower"] == box["lower"], axis=1)
                    & np.all(s["u_upper"] == box["upper"], axis=1))
            if not rows.any():
                raise ValueError(f"{curve_ds.path}: no samples with the box {box['label']}")
            points.append({"label": box["label"], "scale": box["scale"],
                           "box": {"lower": box["lower"], "upper": box["upper"]},
                           "mse": metrics.imitation_mse(u[rows], s["u"][rows])})
            worst = max(worst, metrics.max_violation(u[rows], s["u_lower"][rows],
                                                     s["u_upper"][rows]))
        return {"ood_curve": points, "ood_curve_max_violation": worst}


def closed_loop_scores(policy: Any, env_id: str, dataset: Any, prefix: str = ""
                        ) -> dict[str, Any]:
    """The closed-loop track of ``policy`` in ``env_id`` (its env or a twin) from the
    dataset's test episodes' starts (:func:`~.metrics.episode_starts`), in-dist and OOD box:
    ``{prefix}closed_loop_cost_{test,ood}``, ``..._score_...`` (with ``_reason`` when null),
    ``..._vs_expert_...``, ``success_...``, ``..._diverged_...``, ``..._max_violation``, the
    per-episode record ``{prefix}closed_loop_episodes_{test,ood}``
    (:func:`~.references.episode_record`) and the relative costs against the data's expert on
    the same episodes,
    ``{prefix}rel_cost_{median,iqm}_{test,ood}`` (:func:`~.metrics.relative_cost_summary`;
    null with a reason where the references hold no per-episode expert costs)."""
    refs = references(dataset.dataset_id, None if env_id == dataset.env_id else env_id)
    out: dict[str, Any] = {}
    worst = 0.0
    for box, tag in (("test", "test"), ("test_ood", "ood")):
        r = metrics.closed_loop(policy, env_id, *metrics.episode_starts(dataset[box]))
        J = float(np.mean(r.cost))
        ref = refs["boxes"][box]
        record = episode_record(r, env_id)
        out[f"{prefix}closed_loop_episodes_{tag}"] = record
        out.update(metrics.relative_cost_summary(
            record["cost"], ref.get("episode_cost", {}).get("expert"),
            f"{prefix}rel_cost", tag))
        key = f"{prefix}closed_loop_score_{tag}"
        out[key], reason = closed_loop_score(J, ref)
        if reason is not None:
            out[f"{key}_reason"] = reason
        out[f"{prefix}closed_loop_cost_{tag}"] = J if np.isfinite(J) else None
        out[f"{prefix}closed_loop_diverged_{tag}"] = int(np.sum(r.diverged))
        if not np.isfinite(J):
            out[f"{prefix}closed_loop_cost_{tag}_reason"] = (
                f"{int(np.sum(r.diverged))} of {r.diverged.size} episodes diverged (cost inf)")
        out[f"{prefix}closed_loop_vs_expert_{tag}"] = vs_expert(J, ref)
        out[f"{prefix}success_{tag}"] = float(np.mean(record["success"]))
        worst = max(worst, r.violation)
    out[f"{prefix}closed_loop_max_violation"] = worst
    return out


@dataclass(frozen=True)
class ClosedLoopTrack(Track):
    """Closed-loop episodes in the Gymnasium env from the test initial states, in-dist and OOD
    box, scored against the reference controllers (:mod:`~.references`)."""

    name: str = "closed_loop"

    def evaluate(self, policy, context):
        return closed_loop_scores(policy, context.env_id, context.dataset)


@dataclass(frozen=True)
class ClosedLoopCurveTrack(Track):
    """The closed-loop OOD curve: closed-loop episodes from the test starts under the boxes
    ``s × (in-dist box)``, ``s ∈`` :data:`~kcpo_gym.experts.ood_curve.CURVE_SCALES`, recorded
    per episode (``closed_loop_curve``: ``[{"label", "scale", "box", "cost", "success"}]``);
    success and relative cost against the data's expert at each scale are derived from them
    and the references' curve when the board aggregates them (:func:`~.report.aggregate`)."""

    name: str = "closed_loop_curve"

    def evaluate(self, policy, context):
        split = context.dataset["test"]
        x0, goal = cycled_starts(split, curve_episodes(split, context.curve_scales))
        points, worst = [], 0.0
        for box in curve_boxes(context.env_id, context.curve_scales):
            B = x0.shape[0]
            r = metrics.closed_loop(policy, context.env_id, x0,
                                    np.tile(box["lower"], (B, 1)), np.tile(box["upper"], (B, 1)),
                                    goal)
            points.append({"label": box["label"], "scale": box["scale"],
                           "box": {"lower": box["lower"], "upper": box["upper"]},
                           **episode_record(r, context.env_id)})
            worst = max(worst, r.violation)
        return {"closed_loop_curve": points, "closed_loop_curve_max_violation": worst}


def family_tag(family: str) -> str:
    """The metric-name tag of a box family: ``"paper-ood"`` -> ``"family_paper_ood"``."""
    return "family_" + family.replace("-", "_")


def family_relative_costs(costs: list[Any], reference: dict[str, Any]
                          ) -> tuple[np.ndarray | None, str | None]:
    """The per-episode relative costs ``[n]`` of one family's (or curve scale's) episodes
    against the data's expert's entry there (:func:`~.references.box_references`), or
    ``(None, reason)`` where the expert fails there (under 50% success) or diverged."""
    from kcpo_gym.leaderboard import references

    share, below = reference["success"]["expert"], references.EXPERT_FAILS_BELOW
    if share < below:
        return None, (f"the data's expert succeeds in {share:.0%} of the episodes here (under "
                      f"{below:.0%}): relative cost against a failing expert is not scored")
    expert = reference["episode_cost"]["expert"]
    if any(c is None for c in expert):
        return None, "an episode of the data's expert diverged here"
    return metrics.relative_costs(costs, expert), None


def family_summary(family: str, record: dict[str, Any], reference: dict[str, Any]
                   ) -> dict[str, Any]:
    """A family's scalar metrics from its per-episode ``record`` (``{"cost" [n], "success"
    [n]}``) and the data's expert's ``reference`` there: ``success_<tag>``,
    ``rel_cost_{median,iqm}_<tag>`` (:func:`family_tag`; null with a ``_reason`` where not
    scored or infinite). The track and ``rescore`` both derive them so."""
    tag = family_tag(family)
    out: dict[str, Any] = {f"success_{tag}": float(np.mean(record["success"]))}
    rel, reason = family_relative_costs(record["cost"], reference)
    for stat, fn in (("median", np.median), ("iqm", metrics.iqm)):
        key = f"rel_cost_{stat}_{tag}"
        value = None if rel is None else float(fn(rel))
        out[key] = value if value is not None and np.isfinite(value) else None
        if out[key] is None:
            out[f"{key}_reason"] = reason or (
                f"{int(np.sum(~np.isfinite(rel)))} of {rel.size} episodes diverged")
    return out


@dataclass(frozen=True)
class ClosedLoopFamiliesTrack(Track):
    """Closed-loop episodes under the protocol's named box families (module docstring)."""

    name: str = "closed_loop_families"

    def evaluate(self, policy, context):
        if not context.families:
            raise ValueError("closed_loop_families: the protocol names no box families")
        n, env_id = context.family_episodes, context.env_id
        x0, goal = cycled_starts(context.dataset["test"], n)
        refs = box_references(context.dataset.dataset_id, context.families, n,
                              context.family_seed)["families"]
        out: dict[str, Any] = {}
        records, worst = [], 0.0
        for family in context.families:
            lower, upper = family_boxes(env_id, family, n, context.family_seed)
            r = metrics.closed_loop(policy, env_id, x0, lower, upper, goal)
            record = episode_record(r, env_id)
            records.append({"family": family, "lower": lower.tolist(), "upper": upper.tolist(),
                            **record})
            out.update(family_summary(family, record, refs[family]))
            worst = max(worst, r.violation)
        out["closed_loop_families"] = records
        out["families_max_violation"] = worst
        return out


#: (process id, dataset id, env id, threads) -> the expert's step_ms timed in this process
_EXPERT_TIMES: dict[tuple[Any, ...], float] = {}


def _expert_step_ms(context: EvalContext, start: tuple[Any, ...]) -> float:
    """The data's expert's ``step_ms`` by the policies' protocol, timed once per process,
    dataset and thread setting (the runs of a worker share it: same process, same footing)."""
    import os

    key = (os.getpid(), context.dataset.dataset_id, context.env_id, torch.get_num_threads())
    if key not in _EXPERT_TIMES:
        expert = expert_policy(context.dataset, context.env_id)
        with warnings.catch_warnings():  # an uncertified MPC step is fine for a timing
            warnings.simplefilter("ignore", RuntimeWarning)
            _EXPERT_TIMES[key] = metrics.step_time_ms(expert, context.env_id, *start)
    return _EXPERT_TIMES[key]


@dataclass(frozen=True)
class TimingTrack(Track):
    """``inference_ms``: median wall time of one ``plan`` on the whole test split;
    ``step_ms``: median wall time of one closed-loop control step at batch 1
    (:func:`~.metrics.step_time_ms`, from the first test state with the in-dist box);
    ``expert_step_ms``: the same protocol for the data's expert
    (:func:`~.references.expert_policy`), in the same process and thread settings (timed once
    per process and dataset)."""

    repeats: int = 7
    steps: int = 30
    name: str = "timing"

    def evaluate(self, policy, context):
        s = context.dataset["test"]
        args = [torch.from_numpy(np.array(s[k])) for k in ("x_init", "u_lower", "u_upper")]
        goal = torch.from_numpy(np.array(s["goal"])) if "goal" in s else None
        times = []
        with torch.no_grad():
            policy.plan(*args, goal)  # warm-up
            for _ in range(self.repeats):
                start = time.perf_counter()
                policy.plan(*args, goal)
                times.append(time.perf_counter() - start)
        goal0 = s["goal"][0] if "goal" in s else None
        start = (s["x_init"][0], s["u_lower"][0], s["u_upper"][0], goal0, self.steps)
        step_ms = metrics.step_time_ms(policy, context.env_id, *start)
        return {"inference_ms": 1e3 * statistics.median(times), "step_ms": step_ms,
                "expert_step_ms": _expert_step_ms(context, start)}


@dataclass(frozen=True)
class MismatchTrack(Track):
    """The closed-loop track in a twin env (same state, control and parameters, another
    simulator): a policy trained on the analytic model, scored in a physics engine."""

    @staticmethod
    def _declared_twins() -> dict[str, str]:
        """env -> the engine twin that declares it (``ControlSystem.twin_of``)."""
        from kcpo_gym.envs import canonical_env_id, env_ids, system

        return {canonical_env_id(system(e).twin_of): e for e in env_ids()
                if system(e).twin_of is not None}

    twins: dict[str, str] = field(default_factory=_declared_twins)
    name: str = "mismatch"

    def applies_to(self, env_id):
        return env_id in self.twins

    def evaluate(self, policy, context):
        return closed_loop_scores(policy, self.twins[context.env_id], context.dataset,
                                   prefix="mismatch_")


#: name -> track (the protocol runs the tracks a sweep names, in this order).
TRACKS: dict[str, Track] = {t.name: t for t in (ImitationTrack(), OODCurveTrack(),
                                                ClosedLoopTrack(), ClosedLoopCurveTrack(),
                                                ClosedLoopFamiliesTrack(), TimingTrack(),
                                                MismatchTrack())}
