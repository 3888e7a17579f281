"""The shipped expert datasets: offline load, schema, bounds, true dynamics, OOD twins, quality
(labels against a tight re-solve, and against the exact box-LQ optimum for the linear reacher)."""

import numpy as np
import pytest
import torch
from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub, point_at
from stored_numbers import CROSS_CPU_RTOL

import kcpo_gym.data as kd
from kcpo_gym.control import box_lq
from kcpo_gym.envs import env_ids, system
from kcpo_gym.envs.box_families import draw_boxes
from kcpo_gym.experts import BoxDDPExpert, dataset_id_for, default_dataset_ids
from kcpo_gym.experts.mpc import BOX_FAMILIES, COMPILED_SOLVER, DENSE_VERSION, mpc_dataset_ids
from kcpo_gym.experts.ood_curve import family_ood_curve_id, ood_curve_boxes, ood_curve_dataset_id

IDS = default_dataset_ids()
#: Published beside the default ids: the physics-engine variants' T=10 datasets (tested in
#: tests/test_envs_engines.py).
ENGINE_IDS = [dataset_id_for(e, 10) for e in env_ids() if not system(e).differentiable]
#: The leaderboard's OOD-curve sweeps (kcpo_gym.experts.ood_curve) of the analytic envs.
CURVE_IDS = [ood_curve_dataset_id(e, 10) for e in env_ids() if system(e).differentiable]
#: The receding-horizon (mpc) datasets (tested in tests/test_mpc_datasets.py).
MPC_IDS = mpc_dataset_ids()
#: The dense (every-step) mpc datasets and their OOD curves (the MPC's labels on their states).
DENSE_IDS = mpc_dataset_ids(version=DENSE_VERSION)
DENSE_CURVE_IDS = [family_ood_curve_id(i) for i in DENSE_IDS]
#: Published, not shipped: the T=20 sets and the dense mpc sets with their curves, served by the
#: Hub on loopback (tests/hub_server.py).
#: The mpc v0 sets' OOD curves (their MPC's labels), published and not shipped either.
MPC_CURVE_IDS = [family_ood_curve_id(i) for i in MPC_IDS]
#: The box-randomized mpc datasets (SPEC §4c), published and not shipped.
BOXES_IDS = mpc_dataset_ids(variant="boxes")
REMOTE_IDS = [i for i in IDS if "-T20-" in i] + DENSE_IDS + DENSE_CURVE_IDS + MPC_CURVE_IDS + \
    BOXES_IDS
REMOTE = DATASETS_FIXTURE


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    """An empty cache; the only remote is the Hub on loopback, at its commit."""
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "empty-cache"))
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}) as hub:
        point_at(monkeypatch, hub)
        monkeypatch.setenv("KCPO_GYM_REMOTE",
                           f"hf://{DATASET_REPO}@{hub.commit('dataset', DATASET_REPO)}")
        yield


def test_manifest_lists_all_default_ids():
    assert sorted(kd.list_datasets()) == sorted(IDS + ENGINE_IDS + CURVE_IDS + MPC_IDS +
                                                MPC_CURVE_IDS + DENSE_IDS + DENSE_CURVE_IDS +
                                                BOXES_IDS)


def test_every_published_id_but_t20_ships_and_t20_is_on_the_remote(monkeypatch):
    """The package ships every published file but the T=20 sets (datasets/ + zoo/ stay under
    30 MB); those are published (sha256 in the manifest), in remote/, and need a remote offline."""
    assert REMOTE_IDS and sorted(kd.shipped_datasets()) == sorted(
        set(kd.list_datasets()) - set(REMOTE_IDS))
    for dataset_id in REMOTE_IDS:
        entry = kd.get_entry(dataset_id)
        assert entry.published and (REMOTE / entry.hub.path).stat().st_size == entry.size
    monkeypatch.delenv("KCPO_GYM_REMOTE")
    with pytest.raises(kd.DatasetNotFoundError, match="KCPO_GYM_REMOTE"):
        kd.load(REMOTE_IDS[0])


@pytest.mark.parametrize("dataset_id", DENSE_IDS)
def test_dense_mpc_set_from_the_hub(dataset_id):
    """Every step of the v0 protocol's episodes (100 train, 20 per other split), each label
    certified, fetched from the Hub (loopback) at its commit and checked by sha256; its OOD
    curve holds the MPC's certified labels on its test states."""
    ds = kd.load(dataset_id, progress=False)
    assert ds.source == "remote" and ds.path.stat().st_size == kd.get_entry(dataset_id).size
    episodes = {"train": 100, "val": 20, "test": 20, "val_ood": 20, "test_ood": 20}
    assert ds.counts == {k: 100 * v for k, v in episodes.items()}
    assert ds.metadata["expert"]["parameters"]["keep"] == 1
    assert ds.metadata["expert"]["parameters"]["decrease_tol"] == 1e-7
    for split, count in episodes.items():
        s = ds[split]
        assert s["converged"].all()
        np.testing.assert_array_equal(np.sort(s["t"]), np.repeat(np.arange(100), count))
        np.testing.assert_array_equal(s["u"], s["u_plan"][:, :ds.horizon])
    curve = kd.load(family_ood_curve_id(dataset_id), progress=False)
    c, test = curve["test"], ds["test"]
    N = test.n_samples  # every test state, under every box
    assert c.n_samples == N * len(ood_curve_boxes(ds.env_id)) and c["converged"].mean() > 0.99
    np.testing.assert_array_equal(c["x_init"][:N], test["x_init"])
    # at scale 1 the labels are the data's own certified plans
    np.testing.assert_allclose(c["u"][:N], test["u"], atol=1e-9)


@pytest.mark.parametrize("dataset_id", BOXES_IDS)
def test_box_randomized_set_from_the_hub(dataset_id):
    """200 train and 40 episodes per other split, every step, each label certified by the
    compiled solver; each episode's box the family draw, the first starts the dense set's."""
    ds = kd.load(dataset_id, progress=False)
    assert ds.source == "remote" and ds.path.stat().st_size == kd.get_entry(dataset_id).size
    params = ds.metadata["expert"]["parameters"]
    episodes = {"train": 200, "val": 40, "test": 40, "val_ood": 40, "test_ood": 40}
    assert ds.counts == {k: 100 * v for k, v in episodes.items()}
    assert params["keep"] == 1 and params["solver"] == COMPILED_SOLVER
    dense = kd.load(dataset_id.replace("-boxes-v0", "-v1"), progress=False)
    for k, (split, count) in enumerate(episodes.items()):
        s = ds[split]
        assert s["converged"].all()
        np.testing.assert_array_equal(np.sort(s["t"]), np.repeat(np.arange(100), count))
        lo, hi = draw_boxes(ds.env_id, BOX_FAMILIES[split], count, seed=k)
        np.testing.assert_array_equal(s["u_lower"], lo[s["episode"]])
        np.testing.assert_array_equal(s["u_upper"], hi[s["episode"]])
        at0 = s["t"] == 0
        d0 = dense[split]["t"] == 0
        first = dense[split]["x_init"][d0][np.argsort(dense[split]["episode"][d0])]
        mine = s["x_init"][at0][np.argsort(s["episode"][at0])]
        np.testing.assert_array_equal(mine[:first.shape[0]], first)


@pytest.mark.parametrize("dataset_id", CURVE_IDS)
def test_shipped_ood_curve_dataset(dataset_id):
    """The test states of the default dataset, planned by the expert under each swept box."""
    curve = kd.load(dataset_id)
    assert curve.source == "shipped" and curve.splits == ("test",)
    base = kd.load(dataset_id.replace("/oodcurve-", "/boxddp-"))["test"]
    s = curve["test"]
    boxes = ood_curve_boxes(curve.env_id)
    N = base.n_samples
    assert s.n_samples == N * len(boxes) and s["converged"].all()
    for k, box in enumerate(boxes):
        rows = slice(k * N, (k + 1) * N)
        np.testing.assert_array_equal(s["x_init"][rows], base["x_init"])
        assert (s["u_lower"][rows] == box["lower"]).all()
        assert (s["u_upper"][rows] == box["upper"]).all()
        u = s["u"][rows]
        assert (u >= s["u_lower"][rows][:, None]).all() and (u <= s["u_upper"][rows][:, None]).all()
    # the in-dist box's labels are the default dataset's test labels (same expert, same states)
    np.testing.assert_allclose(s["u"][:N], base["u"], atol=1e-12)


@pytest.mark.parametrize("dataset_id", IDS)
def test_shipped_dataset(dataset_id):
    ds = kd.load(dataset_id, progress=False)
    assert ds.source == ("remote" if dataset_id in REMOTE_IDS else "shipped")
    entry = kd.get_entry(dataset_id)
    assert ds.path.stat().st_size == entry.size
    env_system = system(ds.env_id)
    T = ds.horizon
    assert dataset_id.endswith(f"-T{T}-v0")
    assert ds.counts == {"train": 1000, "val": 100, "test": 100, "val_ood": 100, "test_ood": 100}
    summary = ds.summary()
    for split, s in summary.items():
        assert s["converged_fraction"] >= 0.99, (split, s)
    for split in ds.splits:
        s = ds[split]
        box = env_system.bounds_ood if split.endswith("_ood") else env_system.bounds_in_dist
        assert (s["u_lower"] == box[0]).all() and (s["u_upper"] == box[1]).all()
        u, x = s["u"], s["x"]
        assert (u >= s["u_lower"][:, None]).all() and (u <= s["u_upper"][:, None]).all()
        np.testing.assert_array_equal(x[:, 0], s["x_init"])
        for t in range(T):
            np.testing.assert_allclose(x[:, t + 1], env_system.dynamics(x[:, t], u[:, t]),
                                       atol=1e-8)
    for twin in ("val", "test"):
        np.testing.assert_array_equal(ds[twin]["x_init"], ds[f"{twin}_ood"]["x_init"])
        if env_system.goal_conditioned:
            np.testing.assert_array_equal(ds[twin]["goal"], ds[f"{twin}_ood"]["goal"])
    # the OOD box binds somewhere
    assert summary["test_ood"]["at_bound_fraction"] > 0


@pytest.mark.parametrize("dataset_id", [i for i in IDS if "-T10-" in i])
def test_expert_cost_no_worse_than_zero_or_random_controls(dataset_id):
    ds = kd.load(dataset_id)
    expert = BoxDDPExpert(ds.env_id, horizon=ds.horizon)
    env_system = expert.system
    rng = np.random.default_rng(0)
    for split in ("test", "test_ood"):
        s = ds[split]
        x0 = torch.as_tensor(np.array(s["x_init"]))
        goal = torch.as_tensor(np.array(s["goal"])) if "goal" in s else None
        lo, hi = s["u_lower"][:, None], s["u_upper"][:, None]

        def cost_of(u, x0=x0, goal=goal):
            xs = [x0]
            for t in range(ds.horizon):
                xs.append(env_system.dynamics(xs[-1], u[:, t]))
            return expert.plan_cost(torch.stack(xs, 1), u, goal).numpy()

        label_u = torch.as_tensor(np.array(s["u"]))
        np.testing.assert_allclose(cost_of(label_u), s["cost"], rtol=CROSS_CPU_RTOL)
        zero = np.clip(np.zeros_like(s["u"]), lo, hi)
        assert (s["cost"] <= cost_of(torch.as_tensor(zero)) + 1e-6).all()
        for _ in range(10):
            rand = rng.uniform(lo, hi, size=s["u"].shape)
            assert (s["cost"] <= cost_of(torch.as_tensor(rand)) + 1e-6).all()


def _plan_inputs(s, samples):
    """x0, lo, hi, goal (or None) of the first ``samples`` (copies: the split is read-only)."""
    goal = np.array(s["goal"][:samples]) if "goal" in s else None
    return (np.array(s["x_init"][:samples]), np.array(s["u_lower"][:samples]),
            np.array(s["u_upper"][:samples]), goal)


@pytest.mark.filterwarnings("ignore:box_ddp.*not certified:RuntimeWarning")
@pytest.mark.parametrize("dataset_id", IDS)
def test_labels_match_a_tight_re_solve(dataset_id):
    """Box-DDP at tol 1e-9 (500 iterations), warm-started from every test/test_ood label, finds
    no plan cheaper than the label by more than the dataset's own certificate tolerance
    (relative to 1 + |cost|), and 99% of the labels are within 1e-6 of the tight cost: the
    labels are (local) optima, not just better than zero or random controls. (At 1e-9 many
    elements cannot be certified in float64; they keep their cheapest plan, which is compared.)"""
    ds = kd.load(dataset_id)
    tol = ds.metadata["expert"]["parameters"]["tol"]
    assert tol == system(ds.env_id).expert_tol  # labelled with the env's current settings
    tight = BoxDDPExpert(ds.env_id, horizon=ds.horizon, tol=1e-9, max_iter=500)
    for split in ("test", "test_ood"):
        s = ds[split]
        sol = tight.plan(*_plan_inputs(s, None), u_init=np.array(s["u"]))
        best, label = sol.cost.numpy(), s["cost"]
        assert (best <= label + 1e-12 * (1 + np.abs(label))).all()  # it keeps its best plan
        gap = (label - best) / (1.0 + np.abs(best))
        assert gap.max() <= tol, (split, float(gap.max()))
        assert (gap <= 1e-6).mean() >= 0.99, (split, np.sort(gap)[-5:])


@pytest.mark.parametrize("dataset_id", [i for i in IDS if i.startswith("reacher/")])
def test_reacher_labels_are_the_exact_box_lq_optimum(dataset_id):
    """The reacher is linear with a quadratic cost: its plans are a convex box QP, solved exactly
    by box_lq. The labels reach that global optimum's cost within 1e-6 relative."""
    ds = kd.load(dataset_id)
    env_system = system(ds.env_id)
    expert = BoxDDPExpert(ds.env_id, horizon=ds.horizon)
    n, m = env_system.n_state, env_system.n_ctrl
    zero_x, zero_u = torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, m, dtype=torch.float64)
    jacobian = torch.autograd.functional.jacobian
    A = jacobian(lambda x: env_system.dynamics(x, zero_u), zero_x)[0, :, 0]  # [n, n]
    B = jacobian(lambda u: env_system.dynamics(zero_x, u), zero_u)[0, :, 0]  # [n, m]
    for split in ("test", "test_ood"):
        s = ds[split]
        x0, lo, hi, goal = (torch.as_tensor(a) for a in _plan_inputs(s, None))
        C, c = env_system.quadratic_cost_terms(goal)
        qp = box_lq(x0, A, B, C, c, lo, hi, C_final=C[:n, :n], c_final=c[:, :n],
                    horizon=ds.horizon)
        assert qp.converged.all()
        best = expert.plan_cost(qp.x, qp.u, goal).numpy()
        label = s["cost"]
        gap = (label - best) / (1.0 + np.abs(best))
        assert gap.max() <= 1e-6 and gap.min() >= -1e-9, (split, float(gap.max()))


def test_published_file_downloads_from_local_http_remote_and_verifies(tmp_path, monkeypatch):
    from data_support import ServerFaults, serve_directory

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
