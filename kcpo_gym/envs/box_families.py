"""Named families of control boxes: the one definition of how a box is drawn around an env's
in-dist box, shared by the box-randomized datasets (docs/datasets.md) and the leaderboard's box
families (docs/leaderboard.md).

A box is drawn per control and per side as a scale ``s`` of the in-dist box's half-width about
its centre ``c``: ``lower = c − s_lo · (c − lo)``, ``upper = c + s_hi · (hi − c)``.

| family | scales |
|---|---|
| ``train`` | ``s ~ U[0.5, 1.0]``, each side and control on its own (the §4c training draw) |
| ``paper-ood`` | the env's published OOD box (the paper's; ``s = 0.5`` on every analytic env) |
| ``shrunk`` | ``s ~ U[0.3, 0.45]``, each side and control on its own |
| ``skewed`` | one side 1.0, the other 0.25, per control, the side drawn at random |
| ``grown`` | ``s ~ U[1.2, 1.6]``, each side and control on its own |

:func:`draw_boxes` draws ``n`` boxes of a family from a seed, reproducibly
(``numpy.random.default_rng([seed, family index])``; the family's index is its place in
:data:`FAMILIES`, so adding a family at the end changes no earlier draw).
:func:`scaled_box` is the symmetric ``s ×`` box of the closed-loop OOD curve
(:data:`CURVE_SCALES`).
"""

from __future__ import annotations

import numpy as np

from kcpo_gym.envs import system

__all__ = ["CURVE_SCALES", "FAMILIES", "draw_boxes", "family_scales", "outside_training",
           "scaled_box"]

#: family -> (how it draws, parameters): ``uniform`` (low, high) per side and control;
#: ``ood``: the env's published OOD box; ``skewed`` (kept side's scale, shrunk side's scale).
FAMILIES: dict[str, tuple[str, tuple[float, ...]]] = {
    "train": ("uniform", (0.5, 1.0)),
    "paper-ood": ("ood", ()),
    "shrunk": ("uniform", (0.3, 0.45)),
    "skewed": ("skewed", (1.0, 0.25)),
    "grown": ("uniform", (1.2, 1.6)),
}
#: The symmetric scales of the box board's closed-loop OOD curve (down to where the MPC fails).
CURVE_SCALES = (1.6, 1.3, 1.0, 0.75, 0.5, 0.4, 0.3, 0.25)


def outside_training(family: str) -> bool:
    """Whether some box of ``family`` has a side scaled outside ``train``'s range (``shrunk``,
    ``skewed``, ``grown``; ``paper-ood``, at ``s = 0.5``, is on its edge, not outside)."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown box family {family!r}; known: {', '.join(FAMILIES)}")
    low, high = FAMILIES["train"][1]
    kind, params = FAMILIES[family]
    if kind == "ood":
        return False
    if kind == "uniform":
        return params[1] < low or params[0] > high
    return any(s < low or s > high for s in params)


def _in_dist(env_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(b, dtype=np.float64) for b in system(env_id).bounds_in_dist)
    return lo, hi, (lo + hi) / 2.0


def family_scales(family: str, n: int, n_ctrl: int, seed: int
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The scales ``(s_lo [n, m], s_hi [n, m])`` of ``n`` draws of ``family`` (None for
    ``paper-ood``, which is a box, not a scale). ``ValueError`` naming an unknown family."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown box family {family!r}; known: {', '.join(FAMILIES)}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected a positive int, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    kind, params = FAMILIES[family]
    if kind == "ood":
        return None
    rng = np.random.default_rng([int(seed), list(FAMILIES).index(family)])
    if kind == "uniform":
        low, high = params
        return (rng.uniform(low, high, size=(n, n_ctrl)),
                rng.uniform(low, high, size=(n, n_ctrl)))
    keep, shrink = params
    lower_shrunk = rng.random(size=(n, n_ctrl)) < 0.5
    return (np.where(lower_shrunk, shrink, keep), np.where(lower_shrunk, keep, shrink))


def draw_boxes(env_id: str, family: str, n: int, seed: int = 0
               ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` boxes of ``family`` around ``env_id``'s in-dist box: ``(lower [n, m], upper [n, m])``
    float64, each ``lower < upper`` (module docstring). The same ``(env, family, n, seed)``
    always gives the same boxes; a caller records the boxes it drew beside what it measured."""
    lo, hi, c = _in_dist(env_id)
    m = lo.shape[0]
    scales = family_scales(family, n, m, seed)
    if scales is None:
        ood_lo, ood_hi = (np.asarray(b, dtype=np.float64) for b in system(env_id).bounds_ood)
        return np.tile(ood_lo, (n, 1)), np.tile(ood_hi, (n, 1))
    s_lo, s_hi = scales
    return c - s_lo * (c - lo), c + s_hi * (hi - c)


def scaled_box(env_id: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric box ``scale ×`` the in-dist half-width about its centre: ``(lower [m],
    upper [m])``."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"scale: expected a positive number, got {scale!r}")
    lo, hi, c = _in_dist(env_id)
    return c - scale * (c - lo), c + scale * (hi - c)
