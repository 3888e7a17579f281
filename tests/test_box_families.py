"""The box families: each draw lies in its family's range of scales about the in-dist box, per
side and control; draws are seeded and reproducible; ``paper-ood`` is the published OOD box."""

import numpy as np
import pytest

from kcpo_gym.envs import system
from kcpo_gym.envs.box_families import CURVE_SCALES, FAMILIES, draw_boxes, scaled_box

ENVS = ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
        "KCPO/DifferentialDrive-v1")
RANGES = {"train": (0.5, 1.0), "shrunk": (0.3, 0.45), "grown": (1.2, 1.6)}


def _scales(env_id, lower, upper):
    lo, hi = system(env_id).bounds_in_dist
    c = (lo + hi) / 2
    return (c - lower) / (c - lo), (upper - c) / (hi - c)


@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_every_draw_lies_in_its_family(env_id, family):
    lower, upper = draw_boxes(env_id, family, 500, seed=3)
    m = system(env_id).n_ctrl
    assert lower.shape == upper.shape == (500, m) and (lower < upper).all()
    s_lo, s_hi = _scales(env_id, lower, upper)
    if family in RANGES:
        a, b = RANGES[family]
        for s in (s_lo, s_hi):
            assert (s >= a - 1e-12).all() and (s <= b + 1e-12).all()
            assert s.min() < a + 0.05 * (b - a) and s.max() > b - 0.05 * (b - a)  # all of it
        assert not np.allclose(s_lo, s_hi)  # each side on its own
    elif family == "skewed":
        pairs = {tuple(p) for p in np.round(np.stack([s_lo, s_hi], -1).reshape(-1, 2), 12)}
        assert pairs == {(1.0, 0.25), (0.25, 1.0)}  # one side kept, the other at a quarter
    else:
        ood_lo, ood_hi = system(env_id).bounds_ood
        assert (lower == ood_lo).all() and (upper == ood_hi).all()


def test_draws_are_seeded_and_families_independent():
    a = draw_boxes("KCPO/Reacher-v0", "train", 40, seed=0)
    b = draw_boxes("KCPO/Reacher-v0", "train", 40, seed=0)
    c = draw_boxes("KCPO/Reacher-v0", "train", 40, seed=1)
    assert all((x == y).all() for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])
    shrunk = draw_boxes("KCPO/Reacher-v0", "shrunk", 40, seed=0)
    unit = [(_scales("KCPO/Reacher-v0", *box)[0] - low) / (high - low)
            for box, (low, high) in ((a, RANGES["train"]), (shrunk, RANGES["shrunk"]))]
    assert not np.allclose(*unit)  # each family its own stream, not one draw rescaled


def test_the_curve_scales_and_bad_input():
    assert CURVE_SCALES == (1.6, 1.3, 1.0, 0.75, 0.5, 0.4, 0.3, 0.25)
    lo, hi = scaled_box("KCPO/Pendulum-v0", 0.25)
    assert lo.tolist() == [-0.5] and hi.tolist() == [0.5]
    with pytest.raises(ValueError, match="family"):
        draw_boxes("KCPO/Pendulum-v0", "tiny", 3)
    with pytest.raises(ValueError, match="seed"):
        draw_boxes("KCPO/Pendulum-v0", "train", 3, seed=-1)
    with pytest.raises(ValueError, match="n:"):
        draw_boxes("KCPO/Pendulum-v0", "train", 0)
    with pytest.raises(ValueError, match="scale"):
        scaled_box("KCPO/Pendulum-v0", 0)


def test_outside_the_training_range_is_read_off_the_scales():
    """shrunk, skewed and grown have a side scaled outside train's [0.5, 1.0]; paper-ood (0.5)
    and train do not; a family drawn inside train's range would not be outside."""
    from kcpo_gym.envs import box_families

    assert [f for f in FAMILIES if box_families.outside_training(f)] == [
        "shrunk", "skewed", "grown"]
    with pytest.raises(ValueError, match="family"):
        box_families.outside_training("nope")
    inside = {**FAMILIES, "inner": ("uniform", (0.6, 0.9)), "edge": ("skewed", (1.0, 0.5))}
    import unittest.mock as mock

    with mock.patch.dict(box_families.FAMILIES, inside):
        assert not box_families.outside_training("inner")
        assert not box_families.outside_training("edge")
