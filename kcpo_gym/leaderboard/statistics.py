"""Interval estimates of the closed-loop cells: a two-level stratified bootstrap.

A closed-loop cell (the success rate, the score, the median or IQM of the relative cost, one
box) pools B episodes from each of S seeds. Its uncertainty has two levels: the seed (training
is chaotic, so seeds differ far more than episodes of one seed do) and the episode (the test
starts). :func:`stratified_bootstrap` resamples both, as rliable does for few-run deep-RL
results:

1. draw S seeds with replacement from the S seeds;
2. within each drawn seed, draw its B episodes with replacement;
3. compute the statistic (:data:`STATISTICS`: ``mean``, ``median``, ``iqm``) over the S·B
   pooled resampled episodes;

repeated :data:`RESAMPLES` times with a seeded generator; the interval is the 2.5% and 97.5%
percentiles of the resampled statistics, the estimate the statistic of the original pooled
episodes. ``scipy.stats.bootstrap`` does not fit: it resamples each sample on its own, one
level, with no resampling of groups and then of members within each drawn group (rliable,
which has it, is archived). The draws are, in this order, ``rng = np.random.default_rng(seed)``,
``rng.integers(0, S, size=(R, S))`` (the seeds of each resample) and ``rng.integers(0, B,
size=(R, S, B))`` (the episodes drawn within each of them), so anyone can redo them.

**Infinite values** (a diverged episode's relative cost is ``+inf``, its per-episode score
``-inf``) count as the worst: they take part in the median and the IQM as
values beyond every finite one, so a statistic (and either bound) may itself be infinite. The
percentiles interpolate linearly between the two neighbouring order statistics as numpy's
default does, except that a point between a finite value and an infinite one is that infinity
(it is unbounded on that side). The JSON of a board cannot hold infinities:
:func:`interval_record` stores an infinite estimate or bound as ``null``, names it in
``unbounded`` and says why in ``reason``, and the tables print it as ``∞``.

```python
from kcpo_gym.leaderboard.statistics import stratified_bootstrap
iv = stratified_bootstrap([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]], "mean")   # 2 seeds x 3 episodes
iv.estimate, iv.lo, iv.hi
```
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

__all__ = ["CONFIDENCE", "METHOD", "RESAMPLES", "SEED", "STATISTICS", "Interval",
           "interval_record", "percentile", "record_values", "resample_indices", "statistic",
           "stratified_bootstrap", "stratified_bootstraps",
           "stratified_bootstraps_across", "stratified_gap"]

#: Resamples per interval (at least 2000, seeded).
RESAMPLES = 2000
#: The interval's coverage.
CONFIDENCE = 0.95
#: The generator seed of every interval (so a board's intervals are reproducible).
SEED = 0
#: The statistics an interval can be of.
STATISTICS = ("mean", "median", "iqm")
#: The method's name, as the board records it.
METHOD = "stratified bootstrap (seeds, then episodes within each seed), percentile"
#: Resamples evaluated at once (bounds the memory of one batch to chunk·S·B values).
_CHUNK = 250


class Interval(NamedTuple):
    """A point estimate with its percentile interval (floats; ``±inf`` where unbounded)."""

    statistic: str  #: one of :data:`STATISTICS`
    estimate: float  #: the statistic of the original pooled episodes
    lo: float  #: the lower percentile, (1 − confidence)/2
    hi: float  #: the upper percentile, (1 + confidence)/2
    seeds: int  #: S, the seeds (groups) resampled
    episodes: int  #: B, the episodes per seed (across strata: all pooled episodes)
    resamples: int  #: R


def _of_sorted(x: np.ndarray, name: str) -> np.ndarray:
    """Statistic ``name`` of rows already sorted along the last axis, ``[..., N]`` -> ``[...]``."""
    n = x.shape[-1]
    with np.errstate(invalid="ignore"):
        if name == "mean":
            return np.mean(x, axis=-1)
        if name == "median":
            return 0.5 * (x[..., (n - 1) // 2] + x[..., n // 2])
        if name == "iqm":
            cut = int(0.25 * n)  # as scipy.stats.trim_mean(x, 0.25)
            return np.mean(x[..., cut:n - cut], axis=-1)
    raise ValueError(f"name: expected one of {', '.join(STATISTICS)}, got {name!r}")


def statistic(values: Any, name: str) -> np.ndarray:
    """``name`` (:data:`STATISTICS`) of ``values [..., N]`` along the last axis -> ``[...]``.
    ``iqm`` is the interquartile mean, the mean of the middle half: 25% cut from each end as
    ``scipy.stats.trim_mean(x, 0.25)`` and :func:`kcpo_gym.leaderboard.metrics.iqm` cut it.
    Infinite values take part as the largest (or smallest) values; the result is infinite
    where one of them decides it."""
    if name not in STATISTICS:
        raise ValueError(f"name: expected one of {', '.join(STATISTICS)}, got {name!r}")
    return _of_sorted(np.sort(np.asarray(values, dtype=np.float64), axis=-1), name)


def percentile(samples: Any, q: float) -> float:
    """The ``q``-th percentile (0–100) of ``samples [R]``: numpy's default linear interpolation
    between the neighbouring order statistics, except that a point between a finite value and
    an infinite one is that infinity (so infinities never give NaN)."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"q: expected a percentile in [0, 100], got {q!r}")
    x = np.sort(np.asarray(samples, dtype=np.float64).ravel())
    if x.size == 0 or np.isnan(x).any():
        raise ValueError("samples: expected a non-empty array without NaN")
    pos = q / 100.0 * (x.size - 1)
    i = int(math.floor(pos))
    frac = pos - i
    low, high = float(x[i]), float(x[min(i + 1, x.size - 1)])
    if frac == 0.0 or low == high:
        return low
    if math.isinf(low) and low < 0:
        return low
    if math.isinf(high):
        return high
    return low + frac * (high - low)


def resample_indices(n_seeds: int, n_episodes: int, resamples: int = RESAMPLES,
                     seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """The draws of :func:`stratified_bootstrap`: ``(seeds [R, S], episodes [R, S, B])``, the
    seeds drawn in each resample and the episodes drawn within each drawn seed (in this order
    from ``np.random.default_rng(seed)``)."""
    for name, value in (("n_seeds", n_seeds), ("n_episodes", n_episodes),
                        ("resamples", resamples)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, n_seeds, size=(resamples, n_seeds))
    episodes = rng.integers(0, n_episodes, size=(resamples, n_seeds, n_episodes))
    return seeds, episodes


@functools.lru_cache(maxsize=8)
def _indices(n_seeds: int, n_episodes: int, resamples: int, seed: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`resample_indices`, kept for the cells of one board (they share S and B)."""
    return resample_indices(n_seeds, n_episodes, resamples, seed)


def stratified_bootstrap(groups: Sequence[Any], name: str, resamples: int = RESAMPLES,
                         confidence: float = CONFIDENCE, seed: int = SEED) -> Interval:
    """The estimate and percentile interval of statistic ``name`` (:data:`STATISTICS`) of the
    pooled episodes of ``groups``: one ``[B]`` array of per-episode values per seed (floats or
    bools; ``±inf`` allowed, NaN not), every seed with the same B episodes (the same test
    starts). Seeds are resampled, then episodes within each drawn seed (module docstring).
    ``ValueError`` naming the argument for no groups, ragged or empty groups, NaN, fewer than
    2000 resamples or a confidence outside (0, 1)."""
    return stratified_bootstraps(groups, (name,), resamples, confidence, seed)[name]


def stratified_bootstraps(groups: Sequence[Any], names: Sequence[str],
                          resamples: int = RESAMPLES, confidence: float = CONFIDENCE,
                          seed: int = SEED) -> dict[str, Interval]:
    """:func:`stratified_bootstrap` of several statistics on the same draws (one resampling,
    one sort per resample): ``{name: Interval}``."""
    return stratified_bootstraps_across([groups], names, resamples, confidence, seed)


def stratified_bootstraps_across(strata: Sequence[Sequence[Any]], names: Sequence[str],
                                 resamples: int = RESAMPLES, confidence: float = CONFIDENCE,
                                 seed: int = SEED) -> dict[str, Interval]:
    """The intervals of statistics ``names`` of episodes pooled over several strata (envs):
    ``strata[k]`` is env k's list of ``[B_k]`` per-seed arrays. Each resample draws, stratum by
    stratum (in order, from one generator), that stratum's seeds and then episodes as
    :func:`stratified_bootstrap` does, and computes the statistic over everything drawn
    (rliable's stratification by task). One stratum is exactly :func:`stratified_bootstrap`.
    ``Interval.seeds``/``episodes`` are the totals of seeds and of pooled episodes."""
    for name in names:
        if name not in STATISTICS:
            raise ValueError(f"name: expected one of {', '.join(STATISTICS)}, got {name!r}")
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) \
            or resamples < RESAMPLES:
        raise ValueError(f"resamples: expected an integer >= {RESAMPLES}, got {resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence!r}")
    if not strata:
        raise ValueError("strata: expected at least one stratum")
    datas = []
    for k, groups in enumerate(strata):
        arrays = [np.asarray(g, dtype=np.float64) for g in groups]
        where = "groups" if len(strata) == 1 else f"strata[{k}]"
        if not arrays:
            raise ValueError(f"{where}: expected at least one seed's episodes")
        sizes = {a.shape for a in arrays}
        if len(sizes) != 1 or arrays[0].ndim != 1 or arrays[0].size == 0:
            raise ValueError(f"{where}: expected one non-empty [B] array per seed, all of one "
                             f"length; got shapes {sorted(sizes)}")
        data = np.stack(arrays)  # [S, B]
        if np.isnan(data).any():
            raise ValueError(f"{where}: NaN among the episodes (a diverged episode is ±inf)")
        datas.append(data)
    if len(datas) == 1:
        draws = [_indices(*datas[0].shape, int(resamples), seed)]
    else:
        rng = np.random.default_rng(seed)
        draws = []
        for data in datas:
            S, B = data.shape
            draws.append((rng.integers(0, S, size=(resamples, S)),
                          rng.integers(0, B, size=(resamples, S, B))))
    stats = {name: np.empty(resamples) for name in names}
    for start in range(0, resamples, _CHUNK):
        stop = min(start + _CHUNK, resamples)
        parts = [data[s_idx[start:stop, :, None], e_idx[start:stop]].reshape(stop - start, -1)
                 for data, (s_idx, e_idx) in zip(datas, draws)]  # [r, S_k * B_k] each
        pooled = np.sort(np.concatenate(parts, axis=1), axis=-1)
        for name in names:
            stats[name][start:stop] = _of_sorted(pooled, name)
    alpha = 100.0 * (1.0 - confidence) / 2.0
    everything = np.concatenate([d.ravel() for d in datas])
    n_seeds = sum(d.shape[0] for d in datas)
    per_seed = datas[0].shape[1] if len(datas) == 1 else everything.size
    return {name: Interval(name, float(statistic(everything, name)),
                           percentile(stats[name], alpha),
                           percentile(stats[name], 100.0 - alpha), n_seeds, per_seed,
                           int(resamples))
            for name in names}


def stratified_gap(first: Sequence[Any], second: Sequence[Any], resamples: int = RESAMPLES,
                   confidence: float = CONFIDENCE, seed: int = SEED) -> Interval:
    """The difference of means ``mean(first) − mean(second)`` of one row's episodes under two
    conditions (the generalization gap: success on ``train`` minus success on a family), with
    its percentile interval: ``first[s]``, ``second[s]`` are seed ``s``'s ``[B₁]`` and ``[B₂]``
    per-episode values. Each resample draws S seeds with replacement (the same seeds for both
    conditions: a seed's network is scored under both), then within each drawn seed its
    episodes of each condition on their own; the draws are, in this order, from
    ``np.random.default_rng(seed)``: ``integers(0, S, (R, S))``, ``integers(0, B₁, (R, S,
    B₁))``, ``integers(0, B₂, (R, S, B₂))``. Finite values only (success is 0/1)."""
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) \
            or resamples < RESAMPLES:
        raise ValueError(f"resamples: expected an integer >= {RESAMPLES}, got {resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence!r}")
    data = []
    for name, groups in (("first", first), ("second", second)):
        arrays = [np.asarray(g, dtype=np.float64) for g in groups]
        if not arrays or len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1 \
                or arrays[0].size == 0:
            raise ValueError(f"{name}: expected one non-empty [B] array per seed, all of one "
                             "length")
        stacked = np.stack(arrays)
        if not np.isfinite(stacked).all():
            raise ValueError(f"{name}: expected finite per-episode values")
        data.append(stacked)
    a, b = data
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"second: {b.shape[0]} seeds for the first's {a.shape[0]}")
    S = a.shape[0]
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, S, size=(resamples, S))
    ea = rng.integers(0, a.shape[1], size=(resamples, S, a.shape[1]))
    eb = rng.integers(0, b.shape[1], size=(resamples, S, b.shape[1]))
    gaps = (a[seeds[..., None], ea].mean(axis=(1, 2))
            - b[seeds[..., None], eb].mean(axis=(1, 2)))
    alpha = 100.0 * (1.0 - confidence) / 2.0
    return Interval("mean", float(a.mean() - b.mean()), percentile(gaps, alpha),
                    percentile(gaps, 100.0 - alpha), S, int(a.shape[1] + b.shape[1]),
                    int(resamples))


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def interval_record(interval: Interval | None, reason: str | None = None) -> dict[str, Any]:
    """The board's JSON of an interval: ``{"method", "statistic", "estimate", "ci95": [lo,
    hi], "unbounded": [the fields that are infinite], "seeds", "episodes", "resamples",
    "confidence", "generator_seed", "reason"}`` (numbers or null: an infinite estimate or bound
    is null and named in ``unbounded``, ``"+inf"`` or ``"-inf"`` after the field, e.g.
    ``"hi:+inf"``). ``interval`` None (no per-episode data): every number null, with
    ``reason``."""
    if interval is None:
        return {"method": METHOD, "statistic": None, "estimate": None, "ci95": [None, None],
                "unbounded": [], "seeds": 0, "episodes": 0, "resamples": 0,
                "confidence": CONFIDENCE, "generator_seed": SEED,
                "reason": reason or "no per-episode record"}
    fields = (("estimate", interval.estimate), ("lo", interval.lo), ("hi", interval.hi))
    unbounded = [f"{k}:{'+' if v > 0 else '-'}inf" for k, v in fields if math.isinf(v)]
    record: dict[str, Any] = {
        "method": METHOD, "statistic": interval.statistic,
        "estimate": _finite(interval.estimate),
        "ci95": [_finite(interval.lo), _finite(interval.hi)], "unbounded": unbounded,
        "seeds": interval.seeds, "episodes": interval.episodes,
        "resamples": interval.resamples, "confidence": CONFIDENCE, "generator_seed": SEED}
    if reason is not None or unbounded:
        record["reason"] = reason or ("diverged episodes count as the worst: "
                                      + ", ".join(unbounded) + " is unbounded")
    return record


def record_values(record: dict[str, Any]) -> tuple[float | None, float | None, float | None]:
    """``(estimate, lo, hi)`` of an :func:`interval_record`, an unbounded field as ``±inf``,
    a missing one as None."""
    signs = {u.split(":")[0]: (math.inf if u.endswith("+inf") else -math.inf)
             for u in record.get("unbounded", [])}
    ci = record.get("ci95") or [None, None]
    out = []
    for key, value in (("estimate", record.get("estimate")), ("lo", ci[0]), ("hi", ci[1])):
        out.append(signs.get(key, value))
    return out[0], out[1], out[2]
