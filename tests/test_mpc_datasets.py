"""The receding-horizon (MPC) expert datasets ``<env>/mpc-H<H>-T<T>-v0``: ids, the generator's
protocol (starts, DART noise, kept steps, certified H-step labels), determinism, resume, verify,
the registry and CLI, and the shipped files.

The protocol is shrunk for speed (a few episodes of 21 steps, pendulum H=20, T=10); the labels
are checked against arithmetic written here: the H-step cost rolled out with the system's
dynamics and stage cost, an independent bounded descent (L-BFGS-B inside the box), the noise
draw re-done from its documented seed."""

import importlib
import subprocess
import sys

import numpy as np
import pytest
import torch
from mpc_support import descent_gain as mpc_descent_gain

import kcpo_gym.data as kd
from kcpo_gym.data import cli
from kcpo_gym.data.schema import SPLITS, format_dataset_id, parse_dataset_id
from kcpo_gym.data.verify import regenerate_and_compare
from kcpo_gym.envs import system
from kcpo_gym.experts import mpc
from kcpo_gym.policies import ExpertPolicy

SMALL_ID = "pendulum/mpc-H20-T10-v0"
SMALL_EPISODES = {"train": 3, "val": 2, "test": 2, "val_ood": 2, "test_ood": 2}
SMALL_STEPS = 21  # kept steps t = 0, 10, 20
CREATED = "2026-01-01T00:00:00Z"


@pytest.fixture
def small(generating_home, monkeypatch):
    """The real entry-point generator on a shrunk protocol, an empty home and no manifest."""
    monkeypatch.setattr(mpc, "EPISODES", SMALL_EPISODES)
    monkeypatch.setattr(mpc, "STEPS", SMALL_STEPS)
    return generating_home


def horizon_cost(env_system, x0, u, goal=None):
    """Σ_{t<H} c(x_t, u_t) + the state part of c at x_H, rolled out here (torch, x0 [n],
    u [H, m])."""
    x, J = x0[None], 0.0
    g = None if goal is None else goal[None]
    for t in range(u.shape[0]):
        J = J + env_system.stage_cost(x, u[t:t + 1], g)[0]
        x = env_system.dynamics(x, u[t:t + 1])
    return J + env_system.final_cost(x, g)[0]


def descent_gain(env_system, x0, lo, hi, u_plan, goal=None):
    """The one independent check (``tests/mpc_support.py``): the relative decrease of the
    label's H-step cost by L-BFGS-B inside the box."""
    return mpc_descent_gain(env_system.env_id, x0, lo, hi, u_plan, goal).gain


# -- ids ---------------------------------------------------------------------------------------
def test_ids_name_H_and_T_and_H_below_2T_is_refused():
    assert parse_dataset_id("cartpole-swingup/mpc-H40-T10-v0") == \
        ("cartpole-swingup", "mpc", 10, 0, 0, 40, None)
    assert parse_dataset_id("differential-drive-v1/mpc-H40-T10-seed2-v0").plan_horizon == 40
    assert parse_dataset_id("pendulum/boxddp-T10-v0").plan_horizon is None
    assert format_dataset_id("reacher", 10, expert="mpc", plan_horizon=60) == \
        "reacher/mpc-H60-T10-v0"
    assert mpc.mpc_dataset_id("KCPO/Pendulum-v0", 40) == "pendulum/mpc-H40-T10-v0"
    assert mpc.resolve_mpc_dataset_id("differential-drive-v1/mpc-H40-T10-v0") == \
        ("KCPO/DifferentialDrive-v1", 40, 10, 0)
    assert parse_dataset_id("pendulum/mpc-H20-T10-v0").plan_horizon == 20  # H = 2T is fine
    for bad in ("pendulum/mpc-H19-T10-v0", "pendulum/mpc-H5-T10-v0", "pendulum/mpc-H10-T10-v0"):
        with pytest.raises(ValueError, match="at least 2T"):
            parse_dataset_id(bad)
        with pytest.raises(ValueError, match="dataset id"):
            kd.load(bad, generate=True)
    with pytest.raises(ValueError, match="at least 2T"):
        format_dataset_id("pendulum", 10, expert="mpc", plan_horizon=15)
    # v1 is the dense version of the same protocol (every step kept); no other version exists
    assert mpc.resolve_mpc_dataset_id("pendulum/mpc-H40-T10-v1") == ("KCPO/Pendulum-v0", 40, 10, 0)
    assert mpc.mpc_dataset_id("KCPO/Pendulum-v0", 40, version=1) == "pendulum/mpc-H40-T10-v1"
    assert (mpc.version_keep(0), mpc.version_keep(1)) == (mpc.KEEP, 1)
    for bad in ("pendulum/mpc-T10-v0", "pendulum/boxddp-T10-v0", "pendulum/mpc-H40-T10-v2",
                "nope/mpc-H40-T10-v0"):
        with pytest.raises(ValueError, match="dataset_id"):
            mpc.resolve_mpc_dataset_id(bad)
    with pytest.raises(ValueError, match="version"):
        mpc.mpc_dataset_id("KCPO/Pendulum-v0", 40, version=2)


def test_cli_generate_with_H_below_2T_exits_2_with_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "kcpo_gym.cli", "datasets", "generate",
                        "pendulum/mpc-H5-T10-v0", "--no-progress"], capture_output=True,
                       text=True, timeout=120, env={"KCPO_GYM_HOME": str(tmp_path),
                                                    "PATH": "/usr/bin:/bin"})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "at least 2T" in lines[0] and "Traceback" not in r.stderr
    assert not list(tmp_path.rglob("*.h5"))


# -- the protocol ------------------------------------------------------------------------------
def test_labels_are_certified_inside_their_boxes_and_follow_the_protocol(small):
    path = mpc.generate_mpc_dataset(SMALL_ID, small / "p.h5", progress=False)
    env_system = system("pendulum")
    tol, max_iter = mpc.mpc_settings("pendulum")
    with kd.open_dataset(path) as ds:
        meta = ds.metadata
        assert ds.horizon == 10 and ds.plan_horizon == 20 and meta["plan_horizon"] == 20
        params = meta["expert"]["parameters"]
        assert meta["expert"]["name"] == "mpc"
        assert (params["horizon"], params["tol"], params["max_iter"]) == (20, tol, max_iter)
        assert (params["noise"], params["keep"], params["seed"]) == (0.1, 10, 0)
        assert params["episodes"] == SMALL_EPISODES and tol <= 1e-5
        assert meta["unconverged_plans"] == 0
        for k, split in enumerate(SPLITS):
            s = ds[split]
            B = SMALL_EPISODES[split]
            assert s.n_samples == 3 * B
            np.testing.assert_array_equal(s["t"], np.repeat([0, 10, 20], B))
            np.testing.assert_array_equal(s["episode"], np.tile(np.arange(B), 3))
            box = env_system.bounds_ood if split.endswith("_ood") else env_system.bounds_in_dist
            assert (s["u_lower"] == box[0]).all() and (s["u_upper"] == box[1]).all()
            # each split's own episodes: starts from the sampler with default_rng([seed, k, 0])
            starts = env_system.sample_initial_states(B, np.random.default_rng([0, k, 0]))
            np.testing.assert_array_equal(s["x_init"][s["t"] == 0], starts)
            assert s["converged"].all()
            u_plan, u, x = s["u_plan"], s["u"], s["x"]
            assert u_plan.shape == (3 * B, 20, 1) and x.shape == (3 * B, 11, 3)
            assert (u_plan >= s["u_lower"][:, None]).all()
            assert (u_plan <= s["u_upper"][:, None]).all()
            np.testing.assert_array_equal(u, u_plan[:, :10])
            np.testing.assert_array_equal(x[:, 0], s["x_init"])
            for t in range(10):  # the states the first T controls predict
                np.testing.assert_allclose(x[:, t + 1], env_system.dynamics(x[:, t], u[:, t]),
                                           atol=1e-10)
            for i in range(s.n_samples):  # cost: the H-step plan's own cost
                J = horizon_cost(env_system, torch.tensor(s["x_init"][i]),
                                 torch.tensor(u_plan[i])).item()
                assert abs(J - s["cost"][i]) <= 1e-9 * max(1.0, abs(J))
        # no bounded descent lowers a label's H-step cost by more than 1e-4·max(1, |J|)
        for split, i in (("train", 0), ("train", 4), ("val_ood", 1), ("test", 5)):
            s = ds[split]
            assert descent_gain(env_system, s["x_init"][i], s["u_lower"][i], s["u_upper"][i],
                                s["u_plan"][i]) <= 1e-4, (split, i)
        rebuilt = ExpertPolicy.from_dataset_metadata(meta)
        assert rebuilt.horizon == 20 and rebuilt.expert.tol == tol
        assert rebuilt.expert.max_iter == max_iter and rebuilt.env_id == "KCPO/Pendulum-v0"


def test_noise_is_the_documented_draw_and_moves_the_next_state(small):
    """Every step kept: each next start is the dynamics of the executed control, the clean
    plan's first control plus σ·z clipped into the box, z from default_rng([seed, k, 1, t])."""
    episodes = {"train": 2, "val_ood": 2}
    splits, counts = mpc.run_mpc_episodes("KCPO/Pendulum-v0", 20, 10, seed=4,
                                          episodes=episodes, steps=6, keep=1, progress=False)
    env_system = system("pendulum")
    moved = 0.0
    for split, B in episodes.items():
        k = SPLITS.index(split)
        s = splits[split]
        lo, hi = s["u_lower"][:B], s["u_upper"][:B]
        for t in range(5):
            now, nxt = s["t"] == t, s["t"] == t + 1
            z = np.random.default_rng([4, k, 1, t]).standard_normal((B, 1))
            clean = s["u_plan"][now][:, 0]
            executed = np.clip(clean + 0.1 * (hi - lo) * z, lo, hi)
            np.testing.assert_allclose(s["x_init"][nxt],
                                       env_system.dynamics(s["x_init"][now], executed),
                                       atol=1e-12)
            moved = max(moved, float(np.abs(
                env_system.dynamics(s["x_init"][now], clean) - s["x_init"][nxt]).max()))
    assert moved > 1e-3  # the noise is there: the clean control would lead elsewhere
    assert counts["unconverged_plans"] == 0


def test_generation_is_deterministic_loads_and_verifies(small, capsys):
    a = mpc.generate_mpc_dataset(SMALL_ID, small / "a.h5", progress=False, created=CREATED)
    b = mpc.generate_mpc_dataset(SMALL_ID, small / "b.h5", progress=False, created=CREATED)
    assert a.read_bytes() == b.read_bytes()
    ds = kd.load(SMALL_ID, generate=True, progress=False)
    assert ds.source == "generated" and ds.plan_horizon == 20
    with kd.open_dataset(a) as ref:
        for split in ref.splits:
            for field in ref[split]:
                np.testing.assert_array_equal(ds[split][field], ref[split][field])
    cmp = regenerate_and_compare(a)
    assert cmp.ok, cmp.problems
    assert cli.main(["datasets", "verify", str(a), "--regenerate", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "regenerate: OK (bit for bit" in out and "verify: OK" in out, out


def test_first_use_generation_writes_the_published_bytes(small, monkeypatch):
    """A published entry records its file's ``created``: ``load(id, generate=True)`` on a
    machine without the file writes it byte for byte (the sha256 verifies); a manifest whose
    sha256 the generation does not reproduce gets one warning, and the copy is used."""
    import warnings

    from kcpo_gym.data.manifest import make_entry, write_manifest

    published = mpc.generate_mpc_dataset(SMALL_ID, small / "published.h5", progress=False,
                                         created=CREATED)
    key, entry = make_entry(published)
    assert key == SMALL_ID and entry["created"] == CREATED
    shipped = small / "shipped"
    shipped.mkdir()
    manifest = {"format": "kcpo-gym-manifest", "manifest_version": 1, "datasets": {key: entry}}
    write_manifest(shipped / "manifest.json", manifest)
    monkeypatch.setattr(kd.registry, "shipped_dirs", lambda: [shipped])
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = kd.load(SMALL_ID, generate=True, progress=False)
    assert ds.source == "generated" and ds.path.read_bytes() == published.read_bytes()
    manifest["datasets"][key] = {**entry, "sha256": "0" * 64}
    write_manifest(shipped / "manifest.json", manifest)
    with pytest.warns(UserWarning, match="is not the published file"):
        kd.registry.generate(SMALL_ID, progress=False)


def test_verify_catches_a_changed_label(small, capsys):
    path = mpc.generate_mpc_dataset(SMALL_ID, small / "a.h5", progress=False)
    with kd.open_dataset(path) as ds:
        splits = {s: dict(ds[s]) for s in ds.splits}
        meta = dict(ds.metadata)
    splits["test"] = {k: np.array(v) for k, v in splits["test"].items()}
    splits["test"]["u_plan"][0, 15, 0] *= 0.5  # past T: only u_plan shows it
    bad = kd.write_dataset(small / "bad.h5", splits, meta)
    cmp = regenerate_and_compare(bad)
    assert not cmp.ok and any("test/u_plan" in p for p in cmp.problems)


def test_killed_generation_resumes_bit_for_bit(small, monkeypatch):
    class Killed(Exception):
        pass

    calls = []
    label_module = importlib.import_module("kcpo_gym.experts.label")
    real_label = label_module.label

    def plan(*args, **kw):  # the compiled solver of a new id's recipe: one call per step
        calls.append(1)
        if len(calls) == 15:  # after the checkpoint of kept step 10
            raise Killed
        return real_label(*args, **kw)

    target = small / "r.h5"
    with monkeypatch.context() as patch:
        patch.setattr(label_module, "label", plan)
        with pytest.raises(Killed):
            mpc.generate_mpc_dataset(SMALL_ID, target, progress=False, created=CREATED)
        assert not target.exists()
        ckpt = list((small / "r.h5.parts").rglob("state.npz"))
        assert len(ckpt) == 1 and not list((small / "r.h5.parts").rglob("*.tmp*"))
        calls.clear()
        mpc.generate_mpc_dataset(SMALL_ID, target, progress=False, created=CREATED)
        assert len(calls) == SMALL_STEPS - 11  # steps 11..20 planned again, 0..10 resumed
        assert not (small / "r.h5.parts").exists()
    fresh = mpc.generate_mpc_dataset(SMALL_ID, small / "f.h5", progress=False, created=CREATED)
    assert fresh.read_bytes() == target.read_bytes()


def test_schema_refuses_plans_that_disagree(small):
    path = mpc.generate_mpc_dataset(SMALL_ID, small / "a.h5", progress=False)
    with kd.open_dataset(path) as ds:
        splits = {s: {k: np.array(v) for k, v in ds[s].items()} for s in ds.splits}
        meta = dict(ds.metadata)
    bad = {s: dict(v) for s, v in splits.items()}
    bad["val"]["u"] = bad["val"]["u"] * 0.999
    with pytest.raises(ValueError, match=r"u must equal u_plan\[:, :T\]"):
        kd.write_dataset(small / "b.h5", bad, meta)
    bad = {s: dict(v) for s, v in splits.items()}
    del bad["train"]["episode"]
    with pytest.raises(ValueError, match="episode"):
        kd.write_dataset(small / "b.h5", bad, meta)
    bad = {s: {k: v for k, v in f.items() if k not in ("u_plan", "episode", "t")}
           for s, f in splits.items()}
    bad["test"] = splits["test"]
    with pytest.raises(ValueError, match="u_plan"):
        kd.write_dataset(small / "b.h5", bad, meta)
    with pytest.raises(ValueError, match="plan_horizon"):
        kd.write_dataset(small / "b.h5", splits, {**meta, "plan_horizon": 30})
    assert not (small / "b.h5").exists()


# -- the shipped datasets ----------------------------------------------------------------------
SHIPPED = mpc.mpc_dataset_ids()


def test_published_ids_and_horizons():
    assert SHIPPED == ["pendulum/mpc-H40-T10-v0", "cartpole-swingup/mpc-H40-T10-v0",
                       "reacher/mpc-H60-T10-v0", "differential-drive-v1/mpc-H20-T10-v0"]
    for dataset_id in SHIPPED:
        assert dataset_id in kd.list_datasets()


@pytest.mark.parametrize("dataset_id", SHIPPED)
def test_shipped_mpc_dataset(dataset_id, tmp_path, monkeypatch):
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "empty-cache"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    ds = kd.load(dataset_id)
    entry = kd.get_entry(dataset_id)
    assert ds.source == "shipped" and ds.path.stat().st_size == entry.size
    env_system = system(ds.env_id)
    H, T = parse_dataset_id(dataset_id).plan_horizon, ds.horizon
    assert ds.plan_horizon == H == entry.plan_horizon and T == 10
    assert "success" in entry.description and f"H={H}" in entry.description
    assert set(entry.stats["mpc_success"]) == {"in_dist", "ood"}
    assert entry.stats["mpc_success"]["in_dist"] >= 0.95
    need = {"train": (100, 1000), "val": (20, 200), "test": (20, 200), "val_ood": (20, 200),
            "test_ood": (20, 200)}
    assert set(ds.splits) == set(need)
    starts = {}
    for split, (episodes, samples) in need.items():
        s = ds[split]
        assert len(np.unique(s["episode"])) >= episodes and s.n_samples >= samples
        assert (s["t"][s["t"] >= 0] % 10 == 0).all()
        assert np.array_equal(np.unique(s["episode"][s["t"] == 0]), np.unique(s["episode"]))
        box = env_system.bounds_ood if split.endswith("_ood") else env_system.bounds_in_dist
        assert (s["u_lower"] == box[0]).all() and (s["u_upper"] == box[1]).all()
        assert s["converged"].all()
        assert (s["u_plan"] >= s["u_lower"][:, None]).all()
        assert (s["u_plan"] <= s["u_upper"][:, None]).all()
        np.testing.assert_array_equal(s["u"], s["u_plan"][:, :T])
        x, u = s["x"], s["u"]
        for t in range(T):
            np.testing.assert_allclose(x[:, t + 1], env_system.dynamics(x[:, t], u[:, t]),
                                       atol=1e-8)
        starts[split] = s["x_init"][s["t"] == 0]
    for a in need:  # each split its own episodes
        for b in need:
            if a < b:
                assert not np.isin(starts[a][:, 0], starts[b][:, 0]).any(), (a, b)
    # a handful of labels: no bounded descent lowers the H-step cost by more than 1e-4·|J|
    for split, i in (("train", 7), ("test_ood", 3)):
        s = ds[split]
        goal = s["goal"][i] if "goal" in s else None
        assert descent_gain(env_system, s["x_init"][i], s["u_lower"][i], s["u_upper"][i],
                            s["u_plan"][i], goal) <= 1e-4, (split, i)
