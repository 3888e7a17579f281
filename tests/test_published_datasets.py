"""The shipped expert datasets: offline load, schema, bounds, true dynamics, OOD twins, quality."""

import numpy as np
import pytest
import torch

import kcpo_gym.data as kd
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, default_dataset_ids

IDS = default_dataset_ids()


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "empty-cache"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)


def test_manifest_lists_all_default_ids():
    assert sorted(kd.list_datasets()) == sorted(IDS)


@pytest.mark.parametrize("dataset_id", IDS)
def test_shipped_dataset(dataset_id):
    ds = kd.load(dataset_id)
    assert ds.source == "shipped"
    entry = kd.get_entry(dataset_id)
    assert ds.path.stat().st_size == entry.size
    sys = system(ds.env_id)
    T = ds.horizon
    assert dataset_id.endswith(f"-T{T}-v0")
    assert ds.counts == {"train": 1000, "val": 100, "test": 100, "val_ood": 100, "test_ood": 100}
    summary = ds.summary()
    for split, s in summary.items():
        assert s["converged_fraction"] >= 0.99, (split, s)
    for split in ds.splits:
        s = ds[split]
        box = sys.bounds_ood if split.endswith("_ood") else sys.bounds_in_dist
        assert (s["u_lower"] == box[0]).all() and (s["u_upper"] == box[1]).all()
        u, x = s["u"], s["x"]
        assert (u >= s["u_lower"][:, None]).all() and (u <= s["u_upper"][:, None]).all()
        np.testing.assert_array_equal(x[:, 0], s["x_init"])
        for t in range(T):
            np.testing.assert_allclose(x[:, t + 1], sys.dynamics(x[:, t], u[:, t]), atol=1e-8)
    for twin in ("val", "test"):
        np.testing.assert_array_equal(ds[twin]["x_init"], ds[f"{twin}_ood"]["x_init"])
        if sys.goal_conditioned:
            np.testing.assert_array_equal(ds[twin]["goal"], ds[f"{twin}_ood"]["goal"])
    # the OOD box binds somewhere
    assert summary["test_ood"]["at_bound_fraction"] > 0


@pytest.mark.parametrize("dataset_id", [i for i in IDS if "-T10-" in i])
def test_expert_cost_no_worse_than_zero_or_random_controls(dataset_id):
    ds = kd.load(dataset_id)
    expert = BoxDDPExpert(ds.env_id, horizon=ds.horizon)
    sys = expert.system
    rng = np.random.default_rng(0)
    for split in ("test", "test_ood"):
        s = ds[split]
        x0 = torch.as_tensor(s["x_init"])
        goal = torch.as_tensor(s["goal"]) if "goal" in s else None
        lo, hi = s["u_lower"][:, None], s["u_upper"][:, None]

        def cost_of(u, x0=x0, goal=goal):
            xs = [x0]
            for t in range(ds.horizon):
                xs.append(sys.dynamics(xs[-1], u[:, t]))
            return expert.plan_cost(torch.stack(xs, 1), u, goal).numpy()

        np.testing.assert_allclose(cost_of(torch.as_tensor(s["u"])), s["cost"], rtol=1e-9)
        zero = np.clip(np.zeros_like(s["u"]), lo, hi)
        assert (s["cost"] <= cost_of(torch.as_tensor(zero)) + 1e-6).all()
        for _ in range(10):
            rand = rng.uniform(lo, hi, size=s["u"].shape)
            assert (s["cost"] <= cost_of(torch.as_tensor(rand)) + 1e-6).all()


def test_published_file_downloads_from_local_http_remote_and_verifies(tmp_path, monkeypatch):
    from kcpo_gym.data.testing import ServerFaults, serve_directory

    dataset_id = "cartpole-swingup/boxddp-T10-v0"
    shipped = kd.load(dataset_id).path
    entry = kd.get_entry(dataset_id)
    served = tmp_path / "served"
    served.mkdir()
    (served / entry.file).write_bytes(shipped.read_bytes())
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    faults = ServerFaults(drop_after=100_000)  # the first transfer breaks off; the retry resumes
    with serve_directory(served, faults) as server:
        path = kd.download(dataset_id, remote=server.url, progress=False)
    assert path.parent == kd.cache_dir() and path.read_bytes() == shipped.read_bytes()
    assert any(rng for _, rng in faults.requests)  # resumed with a Range request
    ds = kd.load(dataset_id)
    assert ds.source == "cache" and ds.path == path
    # a flipped byte on the remote never lands under the final name
    path.unlink()
    with serve_directory(served, ServerFaults(flip_byte=5000)) as server:
        with pytest.raises(kd.ChecksumError):
            kd.download(dataset_id, remote=server.url, progress=False)
    assert not path.exists() and not list(kd.cache_dir().glob("*.part"))
