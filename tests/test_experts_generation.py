"""Dataset generation by the protocol: schema, OOD twins, determinism, resume, registry hook."""

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym.data.manifest import make_entry, write_manifest
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, generation
from kcpo_gym.experts.generation import (
    dataset_id_for,
    default_dataset_ids,
    generate_dataset,
    generate_splits,
    parse_dataset_id,
)

SMALL = {"train": 12, "val": 4, "test": 4}


def test_dataset_ids():
    assert dataset_id_for("KCPO/CartpoleSwingUp-v0") == "cartpole-swingup/boxddp-T10-v0"
    assert parse_dataset_id("differential-drive/boxddp-T20-v0") == \
        ("KCPO/DifferentialDrive-v0", 20)
    assert len(default_dataset_ids()) == 8
    for bad in ("pendulum/boxddp-T0-v0", "pendulum/boxddp-T10-v1", "nope/boxddp-T10-v0", 3):
        with pytest.raises(ValueError, match="dataset_id"):
            parse_dataset_id(bad)


def test_protocol_draws_train_val_test_from_one_stream():
    sys = system("KCPO/Pendulum-v0")
    states = generation.draw_initial_states("KCPO/Pendulum-v0", 0, SMALL)
    rng = np.random.default_rng(0)
    for split, n in SMALL.items():
        np.testing.assert_array_equal(states[split][0], sys.sample_initial_states(n, rng))


def test_generate_writes_a_valid_dataset_with_ood_twins(tmp_path):
    path = generate_dataset("reacher/boxddp-T10-v0", tmp_path / "r.h5", counts=SMALL,
                            progress=False)
    assert not (tmp_path / "r.h5.parts").exists()
    sys = system("KCPO/Reacher-v0")
    with kd.open_dataset(path) as ds:
        assert ds.counts == {"train": 12, "val": 4, "test": 4, "val_ood": 4, "test_ood": 4}
        assert ds.metadata["expert"]["name"] == "BoxDDPExpert"
        assert ds.metadata["expert"]["parameters"]["tol"] == 1e-3
        for twin in ("val", "test"):
            a, b = ds[twin], ds[f"{twin}_ood"]
            np.testing.assert_array_equal(a["x_init"], b["x_init"])
            np.testing.assert_array_equal(a["goal"], b["goal"])
            assert (a["u_upper"] == sys.bounds_in_dist[1]).all()
            assert (b["u_upper"] == sys.bounds_ood[1]).all()
        for name in ds.splits:
            s = ds[name]
            x, u = s["x"], s["u"]
            assert x.shape == (s.n_samples, 11, 4) and u.shape == (s.n_samples, 10, 2)
            for t in range(10):
                np.testing.assert_allclose(x[:, t + 1], sys.dynamics(x[:, t], u[:, t]),
                                           atol=1e-8)


def test_generation_is_deterministic_and_chunking_changes_nothing():
    a = generate_splits("KCPO/Pendulum-v0", counts=SMALL, progress=False)
    b = generate_splits("KCPO/Pendulum-v0", counts=SMALL, chunk_size=5, progress=False)
    for split in a:
        for field in a[split]:
            np.testing.assert_allclose(a[split][field], b[split][field], rtol=0, atol=1e-12,
                                       err_msg=f"{split}/{field}")


class Killed(BaseException):
    """Stands in for the process being killed mid-run."""


def test_killed_generation_resumes_from_finished_chunks(tmp_path, monkeypatch):
    calls = []
    kill_at = [3]
    real_plan = BoxDDPExpert.plan

    def plan(self, *args, **kw):
        calls.append(1)
        if len(calls) == kill_at[0]:
            raise Killed
        return real_plan(self, *args, **kw)

    monkeypatch.setattr(BoxDDPExpert, "plan", plan)
    monkeypatch.setattr(generation, "generate_splits",
                        lambda *a, **k: generate_splits(*a, **{**k, "chunk_size": 4}))
    target = tmp_path / "p.h5"
    with pytest.raises(Killed):
        generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, progress=False)
    assert not target.exists()
    parts = list((tmp_path / "p.h5.parts").rglob("*.npz"))
    assert len(parts) == 2
    calls.clear()
    kill_at[0] = None
    generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, progress=False)
    # 12 train (3 chunks of 4) + 4 val + 4 val_ood + 4 test + 4 test_ood = 7 chunks, 2 reused
    assert len(calls) == 5
    monkeypatch.undo()
    fresh = generate_splits("KCPO/Pendulum-v0", counts=SMALL, progress=False)
    with kd.open_dataset(target) as ds:
        np.testing.assert_allclose(ds["train"]["u"], fresh["train"]["u"], atol=1e-12)


def test_registry_generate_hook(tmp_path, monkeypatch):
    shipped = tmp_path / "shipped"
    src = generate_dataset("pendulum/boxddp-T10-v0", tmp_path / "src.h5", counts=SMALL,
                           progress=False)
    key, entry = make_entry(src, published=False)
    entry["file"] = "pendulum_boxddp-T10-v0.h5"
    shipped.mkdir()
    write_manifest(shipped / "manifest.json", {"format": "kcpo-gym-manifest",
                                               "manifest_version": 1, "datasets": {key: entry}})
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    monkeypatch.setattr(kd.registry, "shipped_dirs", lambda: [shipped])
    monkeypatch.setattr(generation, "DEFAULT_COUNTS", SMALL)
    with pytest.raises(kd.DatasetNotFoundError):
        kd.load(key)
    ds = kd.load(key, generate=True)
    assert ds.source == "generated" and ds.counts["train"] == 12
    np.testing.assert_allclose(ds["train"]["u"], kd.open_dataset(src)["train"]["u"], atol=1e-12)
