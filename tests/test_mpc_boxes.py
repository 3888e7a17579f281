"""The box-randomized mpc datasets ``<env>/mpc-H<H>-T<T>-boxes-v0`` (SPEC §4c) and the solver a
recipe names (SPEC §3 "Box-DDP at full speed", §4 "Versions that verify").

The protocol is shrunk for speed (a few episodes of a few steps, H=20, T=10, every step kept);
the boxes are checked against :func:`kcpo_gym.envs.box_families.draw_boxes` (the one definition
of the families), the starts against the plain protocol's draw, the labels against
:func:`kcpo_gym.experts.label.label` called here at the stored states with the generator's warm
start, and the executed controls against the documented noise draw."""

import json

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym.data import registry as reg
from kcpo_gym.data.schema import SPLITS, format_dataset_id, parse_dataset_id
from kcpo_gym.data.verify import verify_file
from kcpo_gym.envs import system
from kcpo_gym.envs.box_families import draw_boxes
from kcpo_gym.experts import mpc
from kcpo_gym.experts.generation import (
    RETIRED_SOLVER,
    generate_dataset,
    published_parameters,
)
from kcpo_gym.experts.label import label
from kcpo_gym.policies import ExpertPolicy

TINY_EPISODES = {"train": 4, "val": 2, "test": 2, "val_ood": 2, "test_ood": 2}
#: the plain protocol's counts in the tiny run: train's first 2 starts are its, the rest not
TINY_BASE = {"train": 2, "val": 1, "test": 1, "val_ood": 1, "test_ood": 1}
TINY_STEPS = 6
CREATED = "2026-01-01T00:00:00Z"
ENVS = {"pendulum": "pendulum/mpc-H20-T10-boxes-v0", "reacher": "reacher/mpc-H20-T10-boxes-v0"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``{env: path}``: the real generator on a shrunk boxes protocol (module-wide, generated
    once), an empty home and no manifest entry for these ids."""
    home = tmp_path_factory.mktemp("boxes")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("KCPO_GYM_HOME", str(home / "home"))
        patch.delenv("KCPO_GYM_REMOTE", raising=False)
        patch.setattr(mpc, "BOXES_EPISODES", TINY_EPISODES)
        patch.setattr(mpc, "EPISODES", TINY_BASE)
        patch.setattr(mpc, "STEPS", TINY_STEPS)
        paths = {env: mpc.generate_mpc_dataset(did, home / f"{env}.h5", progress=False,
                                               created=CREATED)
                 for env, did in ENVS.items()}
        yield paths


def _arrays(path):
    with kd.open_dataset(path) as ds:
        return ds.metadata, {s: {k: np.array(v) for k, v in ds[s].items()} for s in ds.splits}


# -- ids ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dataset_id, parts", [
    ("pendulum/mpc-H40-T10-boxes-v0", ("pendulum", "mpc", 10, 0, 0, 40, "boxes")),
    ("differential-drive-v1/mpc-H20-T10-seed3-boxes-v0",
     ("differential-drive-v1", "mpc", 10, 3, 0, 20, "boxes")),
    ("reacher/mpc-H60-T10-v1", ("reacher", "mpc", 10, 0, 1, 60, None)),
])
def test_the_id_grammar_round_trips_the_variant(dataset_id, parts):
    name = parse_dataset_id(dataset_id)
    assert name == parts
    assert format_dataset_id(name.env, name.horizon, name.seed, expert=name.expert,
                             version=name.version, plan_horizon=name.plan_horizon,
                             variant=name.variant) == dataset_id


@pytest.mark.parametrize("bad", ["pendulum/mpc-H40-T10-box-v0", "pendulum/mpc-H40-T10-boxes",
                                 "pendulum/mpc-H40-T10-boxes-seed3-v0",
                                 "pendulum/mpc-H10-T10-boxes-v0"])
def test_other_variants_and_orders_are_refused(bad):
    with pytest.raises(ValueError, match="dataset_id"):
        parse_dataset_id(bad)
    with pytest.raises(ValueError, match="variant"):
        format_dataset_id("pendulum", 10, expert="mpc", plan_horizon=40, variant="box")


def test_the_generators_take_only_their_variants(tmp_path):
    assert mpc.mpc_dataset_id("KCPO/Pendulum-v0", 40, variant="boxes") == \
        "pendulum/mpc-H40-T10-boxes-v0"
    assert mpc.resolve_mpc_dataset_id("reacher/mpc-H60-T10-boxes-v0") == \
        ("KCPO/Reacher-v0", 60, 10, 0)
    with pytest.raises(ValueError, match="boxes-v0"):
        mpc.resolve_mpc_dataset_id("pendulum/mpc-H40-T10-boxes-v1")
    with pytest.raises(ValueError, match="variant"):
        mpc.mpc_dataset_id("pendulum", 40, version=1, variant="boxes")
    with pytest.raises(ValueError, match="this generator writes"):  # the T-step generator
        generate_dataset("pendulum/boxddp-T10-boxes-v0", tmp_path / "x.h5", progress=False)


def test_the_mpc_boxes_family_names_the_published_sets():
    assert "mpc-boxes" in reg.DATA_FAMILIES
    for env, H in mpc.MPC_HORIZONS.items():
        did = reg.family_dataset_id(env, 10, "mpc-boxes")
        assert did == f"{env}/mpc-H{H}-T10-boxes-v0" in kd.list_datasets()
        assert reg.family_dataset_id(env, 10, "mpc-dense") == f"{env}/mpc-H{H}-T10-v1"
    assert mpc.mpc_dataset_ids(variant="boxes") == [
        reg.family_dataset_id(e, 10, "mpc-boxes") for e in mpc.MPC_HORIZONS]


# -- the recipe's solver -------------------------------------------------------------------------
def test_published_recipes_keep_the_retired_solver_and_new_ones_name_the_one_solver():
    for did in mpc.mpc_dataset_ids() + mpc.mpc_dataset_ids(version=mpc.DENSE_VERSION):
        params = published_parameters(did)
        assert "solver" not in params  # written before it was recorded: the torch box_ddp
        assert mpc.recipe_from_parameters(params).solver == RETIRED_SOLVER
    for did in mpc.mpc_dataset_ids(variant="boxes"):
        assert published_parameters(did)["solver"] == mpc.COMPILED_SOLVER
    assert mpc.current_recipe("pendulum").solver == mpc.COMPILED_SOLVER
    assert mpc.mpc_parameters("pendulum", 40, 10, 0)["solver"] == mpc.COMPILED_SOLVER
    with pytest.raises(ValueError, match="solver 'qp'"):
        mpc.recipe_from_parameters({**published_parameters(mpc.mpc_dataset_ids()[0]),
                                    "solver": "qp"})


def test_a_published_file_re_certifies_under_the_compiled_solver():
    """Issue 30 item 3 on a shipped file's test split: every label certified at its stored
    state and plan by the one Box-DDP, its cost within 1e-4·max(1, |J|); the recipe's solver
    name (absent: the retired torch one) does not change the re-solve."""
    ds = kd.load("pendulum/mpc-H40-T10-v0")
    meta = json.loads(json.dumps(ds.metadata))
    split = {k: np.array(v) for k, v in ds["test"].items()}
    torch_run = mpc.certify_labels(meta, split)
    meta["expert"]["parameters"]["solver"] = mpc.COMPILED_SOLVER
    compiled_run = mpc.certify_labels(meta, split)
    for key in ("cost", "converged", "iterations"):
        assert np.array_equal(torch_run[key], compiled_run[key]), key
    for run in (torch_run, compiled_run):
        assert run["converged"].all()
        gap = np.abs(run["cost"] - split["cost"]) / np.maximum(1.0, np.abs(split["cost"]))
        assert gap.max() <= 1e-4
    # most labels need no step under either solver: the stored plan is certified as it is
    assert (compiled_run["iterations"] == 0).mean() > 0.9


# -- the generated file --------------------------------------------------------------------------
def test_each_episode_has_its_family_box_stored_per_sample(tiny):
    for env, path in tiny.items():
        meta, splits = _arrays(path)
        params = meta["expert"]["parameters"]
        assert params["box_families"] == mpc.BOX_FAMILIES and params["keep"] == 1
        sys_ = system(env)
        lo_in, hi_in = (np.asarray(b, float) for b in sys_.bounds_in_dist)
        c = (lo_in + hi_in) / 2
        for k, split in enumerate(SPLITS):
            s = splits[split]
            n_ep = TINY_EPISODES[split]
            want_lo, want_hi = draw_boxes(env, mpc.BOX_FAMILIES[split], n_ep, seed=5 * 0 + k)
            np.testing.assert_array_equal(s["u_lower"], want_lo[s["episode"]])
            np.testing.assert_array_equal(s["u_upper"], want_hi[s["episode"]])
            assert sorted(np.unique(s["episode"])) == list(range(n_ep))
            assert (np.bincount(s["episode"]) == TINY_STEPS).all()  # every step kept
            s_lo = (c - want_lo) / (c - lo_in)
            s_hi = (want_hi - c) / (hi_in - c)
            low, high = (0.3, 0.45) if split in ("val_ood", "test_ood") else (0.5, 1.0)
            for scale in (s_lo, s_hi):
                assert (scale >= low - 1e-12).all() and (scale <= high + 1e-12).all()
            assert not np.allclose(s_lo, s_hi)  # each side its own draw
            u = s["u_plan"]
            assert (u >= s["u_lower"][:, None] - 1e-12).all()
            assert (u <= s["u_upper"][:, None] + 1e-12).all()
        # the splits draw their own boxes, and the seed changes them
        assert not np.array_equal(splits["val"]["u_lower"][:1], splits["train"]["u_lower"][:1])
    other = mpc.episode_boxes("pendulum", 1, TINY_EPISODES, mpc.BOX_FAMILIES)
    again = mpc.episode_boxes("pendulum", 0, TINY_EPISODES, mpc.BOX_FAMILIES)
    _, splits = _arrays(tiny["pendulum"])
    first = splits["train"]["t"] == 0
    np.testing.assert_array_equal(again["train"][0][splits["train"]["episode"][first]],
                                  splits["train"]["u_lower"][first])
    assert not np.array_equal(other["train"][0], again["train"][0])


def test_the_first_starts_are_the_plain_protocols(tiny):
    for env, path in tiny.items():
        _, splits = _arrays(path)
        plain = mpc.split_starts(env, 0, TINY_BASE)
        extra = mpc.split_starts(env, 0, TINY_EPISODES, TINY_BASE)
        for split in SPLITS:
            s = splits[split]
            at0 = s["t"] == 0
            x0 = s["x_init"][at0][np.argsort(s["episode"][at0])]
            nb = TINY_BASE[split]
            np.testing.assert_array_equal(x0[:nb], plain[split][0])
            np.testing.assert_array_equal(x0, extra[split][0])
            if nb < TINY_EPISODES[split]:  # the rest: their own stream, not a longer draw
                rng = np.random.default_rng([0, SPLITS.index(split), 0, 1])
                rest = system(env).sample_initial_states(TINY_EPISODES[split] - nb, rng)
                np.testing.assert_array_equal(
                    x0[nb:], rest[0] if system(env).goal_conditioned else rest)


def test_labels_are_the_compiled_solvers_and_label_reproduces_them(tiny):
    """At every stored state ``label()`` with the generator's warm start (zeros at t = 0, the
    episode's previous plan shifted by one step after) gives the stored plan bit for bit."""
    for env, path in tiny.items():
        meta, splits = _arrays(path)
        p = meta["expert"]["parameters"]
        assert p["solver"] == mpc.COMPILED_SOLVER
        H = meta["plan_horizon"]
        for s in splits.values():
            assert s["converged"].all()
            prev = {(e, t): i for i, (e, t) in enumerate(zip(s["episode"], s["t"]))}
            warm = np.zeros_like(s["u_plan"])
            for i, (e, t) in enumerate(zip(s["episode"], s["t"])):
                if t > 0:
                    u = s["u_plan"][prev[(e, t - 1)]]
                    warm[i] = np.concatenate([u[1:], u[-1:]])
            r = label(s["x_init"], (s["u_lower"], s["u_upper"]), s.get("goal"), env_id=env,
                      horizon=H, warm_start=warm, tol=p["tol"], max_iter=p["max_iter"],
                      decrease_tol=p["decrease_tol"])
            np.testing.assert_array_equal(r.u, s["u_plan"])
            np.testing.assert_array_equal(r.cost, s["cost"])
            np.testing.assert_array_equal(r.iterations, s["iterations"])
            np.testing.assert_array_equal(r.x[:, :meta["horizon"] + 1], s["x"])


def test_dart_noise_is_a_fraction_of_each_episodes_own_box(tiny):
    meta, splits = _arrays(tiny["pendulum"])
    sys_ = system("pendulum")
    s = splits["train"]
    for e in range(TINY_EPISODES["train"]):
        rows = np.flatnonzero(s["episode"] == e)
        rows = rows[np.argsort(s["t"][rows])]
        lo, hi = s["u_lower"][rows[0]], s["u_upper"][rows[0]]
        for a, b in zip(rows[:-1], rows[1:]):
            z = mpc.noise_draw(0, "train", int(s["t"][a]), TINY_EPISODES["train"], 1)[e]
            u = np.clip(s["u_plan"][a, 0] + mpc.NOISE * (hi - lo) * z, lo, hi)
            np.testing.assert_array_equal(sys_.dynamics(s["x_init"][a:a + 1], u[None])[0],
                                          s["x_init"][b])


def test_verify_passes_on_a_boxes_file_and_regenerates_it(tiny, monkeypatch):
    for path in tiny.values():
        report = verify_file(path)
        status = {c.name: c.status for c in report.results}
        assert status == {"format": "ok", "sha256": "not checked", "labels": "ok",
                          "replay": "ok"}, report.results
    monkeypatch.setattr(mpc, "BOXES_EPISODES", TINY_EPISODES)
    monkeypatch.setattr(mpc, "EPISODES", TINY_BASE)
    monkeypatch.setattr(mpc, "STEPS", TINY_STEPS)
    again = mpc.generate_mpc_dataset(ENVS["pendulum"], tiny["pendulum"].with_name("again.h5"),
                                     progress=False, created=CREATED)
    assert again.read_bytes() == tiny["pendulum"].read_bytes()  # deterministic


def test_the_expert_policy_of_a_compiled_recipe_plans_with_it(tiny):
    meta, splits = _arrays(tiny["pendulum"])
    policy = ExpertPolicy.from_dataset_metadata(meta)
    assert policy.solver == mpc.COMPILED_SOLVER and policy.horizon == 20
    s = splits["test"]
    row = int(np.flatnonzero(s["t"] == 0)[0])
    obs = {"state": s["x_init"][row].astype(np.float32),
           "u_lower": s["u_lower"][row].astype(np.float32),
           "u_upper": s["u_upper"][row].astype(np.float32)}
    u = policy.act(obs)
    p = meta["expert"]["parameters"]
    from kcpo_gym.policies.base import parse_observation

    o = parse_observation(policy.system, obs)
    want = label(o.state, (o.u_lower, o.u_upper), env_id="pendulum", horizon=20, tol=p["tol"],
                 max_iter=p["max_iter"], decrease_tol=p["decrease_tol"], retry=False)
    np.testing.assert_allclose(u, want.u[0, 0].astype(np.float32))
    torch_policy = ExpertPolicy.from_dataset_metadata(
        {**meta, "expert": {**meta["expert"], "parameters": {
            k: v for k, v in p.items() if k != "solver"}}})
    assert torch_policy.solver == RETIRED_SOLVER
