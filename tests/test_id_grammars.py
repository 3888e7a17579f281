"""Every whole-string grammar refuses a trailing newline (a regex ending in ``$`` matches before
one): dataset ids, the manifest's file name, sha256 and time stamp, zoo ids. The Hub's commit,
repo and path grammars are tested in ``tests/test_data_hub.py``."""

import json

import pytest

import kcpo_gym.data as kd
from kcpo_gym.data import registry as reg
from kcpo_gym.data.schema import (
    DATASET_ID_PATTERN,
    EXPERT_ID_PATTERN,
    parse_dataset_id,
    validate_dataset_id,
)
from kcpo_gym.policies import zoo

GOOD_ID = "pendulum/boxddp-T10-v0"


@pytest.mark.parametrize("bad", [GOOD_ID + "\n", GOOD_ID + "\n\n", "\n" + GOOD_ID])
def test_a_dataset_id_with_a_newline_is_refused(bad):
    with pytest.raises(ValueError, match="dataset_id"):
        validate_dataset_id(bad)
    with pytest.raises(ValueError, match="dataset_id"):
        parse_dataset_id(bad)
    # the public patterns are safe with .match too
    assert DATASET_ID_PATTERN.match(bad) is None and EXPERT_ID_PATTERN.match(bad) is None
    assert validate_dataset_id(GOOD_ID) == GOOD_ID


@pytest.mark.parametrize("key, bad", [
    ("file", "pendulum_boxddp-T10-v0.h5\n"),
    ("sha256", "a" * 64 + "\n"),
    ("sha256", "a" * 65),
    ("created", "2026-01-01T00:00:00Z\n"),
])
def test_a_manifest_field_with_a_trailing_newline_is_a_manifest_error(key, bad):
    data = json.loads(reg.manifest_path().read_text())
    data["datasets"][GOOD_ID][key] = bad
    with pytest.raises(kd.ManifestError, match=f"{key}"):
        kd.manifest.parse_manifest(data)


@pytest.mark.parametrize("bad", ["kcpo/pendulum-T10-v0\n", "kcpo/pendulum-T10-v01"])
def test_a_zoo_id_with_a_trailing_newline_is_refused(bad):
    assert zoo.parse_zoo_id("kcpo/pendulum-T10-v0").policy == "kcpo"
    with pytest.raises(zoo.ZooError, match="bad zoo id"):
        zoo.parse_zoo_id(bad)
