"""The learned policies: plan contract (shapes, bounds exactly, bad inputs), gradients, acting in
envs, checkpoints, the registry."""

from __future__ import annotations

import json
import math
import struct

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kcpo_gym  # noqa: F401 - registers the envs
from kcpo_gym import policies
from kcpo_gym.data import load as load_dataset
from kcpo_gym.envs import system
from kcpo_gym.policies.training import split_tensors
from kcpo_gym.policies.zoo import ZOO_ENVS

BUILTINS = ["kcpo", "reflexnet", "riccatinet", "rnn"]
#: small networks for the tests that do not need the paper's sizes
SMALL = {"kcpo": {"hidden_dim": 16, "aux_hidden_dim": 16},
         "riccatinet": {"hidden_dim": 16, "aux_hidden_dim": 16},
         "reflexnet": {"hidden_dim": 8}, "rnn": {"hidden_dim": 8}}


def small(name: str, env: str = "pendulum", horizon: int = 10, seed: int = 0, **extra):
    return policies.make(name, env, horizon=horizon, seed=seed, **{**SMALL[name], **extra})


def batch_of(env: str, split: str = "train", rows: int = 100) -> dict[str, torch.Tensor]:
    ds = load_dataset(f"{system(env).short_name}/boxddp-T10-v0")
    return {k: v[:rows] for k, v in split_tensors(ds[split]).items()}


def states(env: str, B: int, seed: int = 0):
    s = system(env)
    drawn = s.sample_initial_states(B, seed)
    x, goal = drawn if s.goal_conditioned else (drawn, None)
    return (torch.from_numpy(x),
            None if goal is None else torch.from_numpy(goal))


# -- registry -----------------------------------------------------------------------------------
def test_list_policies_has_the_builtins_sorted():
    names = policies.list_policies()
    assert names == sorted(names)
    assert set(BUILTINS) <= set(names)


def test_make_takes_short_names_and_seeds_without_touching_the_global_rng():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = policies.make("reflexnet", "pendulum", seed=3, hidden_dim=8)
    after = torch.rand(1)
    assert torch.equal(before, after)
    b = policies.make("reflexnet", "KCPO/Pendulum-v0", seed=3, hidden_dim=8)
    c = policies.make("reflexnet", "pendulum", seed=4, hidden_dim=8)
    assert a.env_id == "KCPO/Pendulum-v0" and a.seed == 3
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_make_rejects_unknown_names_and_options():
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        policies.make("nope", "pendulum")
    with pytest.raises(TypeError, match="hidden_size"):
        policies.make("rnn", "pendulum", hidden_size=3)
    with pytest.raises(ValueError, match="unknown env_id"):
        policies.make("rnn", "pendulumm")


@pytest.mark.parametrize("name", BUILTINS)
def test_config_rebuilds_the_architecture(name):
    p = small(name, "reacher")
    config = p.config
    assert json.loads(json.dumps(config)) == config
    q = type(p)(p.env_id, horizon=p.horizon, **config)
    assert {k: v.shape for k, v in p.state_dict().items()} == \
        {k: v.shape for k, v in q.state_dict().items()}


def test_paper_defaults():
    k = policies.make("kcpo", "cartpole-swingup")
    assert k.config["latent_dim"] == 8 and k.config["hidden_dim"] == 80
    assert k.config["aux_hidden_dim"] == 170
    assert [m.out_features for m in k.model.encoder if isinstance(m, torch.nn.Linear)] == \
        [80, 80, 8]
    assert [m.out_features for m in k.model.decoder if isinstance(m, torch.nn.Linear)] == \
        [80, 80, 80, 5]
    assert {e: policies.make("kcpo", e).config["latent_dim"] for e in ZOO_ENVS} == {
        "KCPO/Pendulum-v0": 2, "KCPO/CartpoleSwingUp-v0": 8, "KCPO/Reacher-v0": 4,
        "KCPO/DifferentialDrive-v0": 4}
    r = policies.make("reflexnet", "reacher")
    assert [m.out_features for m in r.net if isinstance(m, torch.nn.Linear)] == \
        [256, 256, 512, 1024, 20]
    assert r.net[0].in_features == 8  # Reacher: state and goal
    rnn = policies.make("rnn", "pendulum")
    assert rnn.cell.hidden_size == 256
    assert isinstance(rnn.embed_state[1], torch.nn.ReLU)
    assert policies.make("reflexnet", "pendulum", bounds_input=True).net[0].in_features == 5


# -- plan contract --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("env", ZOO_ENVS)
def test_plan_shape_dtype_and_box(name, env):
    p = small(name, env, horizon=7)
    x, goal = states(env, 5)
    m = system(env).n_ctrl
    lo = -torch.rand(5, m, dtype=torch.float64) - 0.01
    hi = torch.rand(5, m, dtype=torch.float64) + 0.01
    u = p.plan(x, lo, hi, goal)
    assert u.shape == (5, 7, m) and u.dtype == torch.float32
    assert ((u.double() >= lo[:, None]) & (u.double() <= hi[:, None])).all()


def _boxes(draw, B, m):
    lo = np.array([[draw(st.floats(-60, 60)) for _ in range(m)] for _ in range(B)])
    width = np.array([[10 ** draw(st.floats(-2.5, 2.5)) for _ in range(m)] for _ in range(B)])
    return lo, lo + width


@st.composite
def plan_inputs(draw, env):
    B = draw(st.integers(1, 6))
    m = system(env).n_ctrl
    lo, hi = _boxes(draw, B, m)
    x, goal = states(env, B, seed=draw(st.integers(0, 2**16)))
    x = x * draw(st.sampled_from([1.0, 3.0]))  # off-distribution states too
    if system(env).unit_pairs:
        x = states(env, B, seed=draw(st.integers(0, 2**16)))[0]
    as32 = draw(st.booleans())
    dtype = torch.float32 if as32 else torch.float64
    return x, torch.tensor(lo, dtype=dtype), torch.tensor(hi, dtype=dtype), goal


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("env", ["pendulum", "reacher"])
def test_plan_stays_in_any_box_exactly(name, env):
    """Asymmetric, per-sample boxes, narrower and far wider than training, given in float32 or
    float64: lo <= u <= hi holds with no tolerance."""
    p = small(name, env)

    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(plan_inputs(env))
    def check(inputs):
        x, lo, hi, goal = inputs
        with torch.no_grad():
            u = p.plan(x, lo, hi, goal).double()
        assert (u >= lo.double()[:, None]).all() and (u <= hi.double()[:, None]).all()

    check()


def test_kcpo_plan_is_the_box_lq_optimum_and_reports_diagnostics():
    from kcpo_gym.control import box_lq

    p = small("kcpo", "cartpole-swingup")
    x, _ = states("cartpole-swingup", 4)
    lo, hi = torch.full((4, 1), -0.3), torch.full((4, 1), 0.2)
    u = p.plan(x, lo, hi)
    q = p.model.problem(x.float(), cost_dtype=torch.float64)  # C = L Lᵀ + floor in float64
    z = p.model.latent_dim
    assert q.C.dtype == torch.float64 and q.A.dtype == torch.float32
    ref = box_lq(q.z0, q.A, q.B, q.C, q.c, lo, hi, C_final=q.C[:, :z, :z], c_final=q.c[:, :z],
                 horizon=10).u
    assert u.dtype == torch.float32 and torch.equal(u, ref.float())
    d = p.last_diagnostics
    assert d.converged.all() and d.active.shape == (4, 10, 1)


def test_riccati_recursion_is_the_unconstrained_optimum():
    """finite_horizon_lqr equals box_lq with a box too wide to bind (float64)."""
    from kcpo_gym.control import box_lq
    from kcpo_gym.policies.riccatinet import finite_horizon_lqr

    g = torch.Generator().manual_seed(0)
    N, z, m, T = 3, 4, 2, 6
    A = torch.eye(z, dtype=torch.float64) + 0.1 * torch.randn(N, z, z, generator=g,
                                                             dtype=torch.float64)
    B = torch.randn(N, z, m, generator=g, dtype=torch.float64)
    L = torch.randn(N, z + m, z + m, generator=g, dtype=torch.float64).tril()
    C = L @ L.mT + 1e-2 * torch.eye(z + m, dtype=torch.float64)
    c = torch.randn(N, z + m, generator=g, dtype=torch.float64)
    z0 = torch.randn(N, z, generator=g, dtype=torch.float64)
    u = finite_horizon_lqr(z0, A, B, C, c, T, C[:, :z, :z], c[:, :z])
    ref = box_lq(z0, A, B, C, c, -1e6, 1e6, C_final=C[:, :z, :z], c_final=c[:, :z],
                 horizon=T).u
    assert torch.allclose(u, ref, atol=1e-8)


def test_squash_is_affine_onto_the_box():
    from kcpo_gym.policies.base import squash_into_box

    y = torch.tensor([[[-50.0], [0.0], [50.0]]])
    u = squash_into_box(y, torch.tensor([[-1.0]]), torch.tensor([[3.0]]))
    assert torch.allclose(u.flatten(), torch.tensor([-1.0, 1.0, 3.0]))
    sym = squash_into_box(torch.tensor([[[0.3]]]), torch.tensor([[-2.0]]), torch.tensor([[2.0]]))
    assert torch.allclose(sym, 2.0 * torch.tanh(torch.tensor(0.3)))


@pytest.mark.parametrize("name", BUILTINS)
def test_bad_inputs_name_the_argument(name):
    p = small(name, "pendulum")
    x, _ = states("pendulum", 2)
    lo, hi = -torch.ones(2, 1), torch.ones(2, 1)
    nan_x = x.clone()
    nan_x[1, 0] = float("nan")
    with pytest.raises(ValueError, match="x_init"):
        p.plan(nan_x, lo, hi)
    with pytest.raises(ValueError, match="x_init"):
        p.plan(x[:, :2], lo, hi)
    with pytest.raises(ValueError, match="u_lower"):
        p.plan(x, torch.tensor([[0.0], [float("nan")]]), hi)
    with pytest.raises(ValueError, match="u_upper"):
        p.plan(x, lo, torch.tensor([[1.0], [float("inf")]]))
    with pytest.raises(ValueError, match="u_lower, u_upper.*lo < hi"):
        p.plan(x, torch.tensor([[0.0], [2.0]]), hi)
    with pytest.raises(ValueError, match="u_lower, u_upper"):
        p.plan(x, -torch.ones(3, 1), hi)
    with pytest.raises(ValueError, match="goal"):
        p.plan(x, lo, hi, goal=x)
    r = small(name, "reacher")
    xr, goal = states("reacher", 2)
    with pytest.raises(ValueError, match="goal"):
        r.plan(xr, -torch.ones(2, 2), torch.ones(2, 2))
    with pytest.raises(ValueError, match="goal"):
        r.plan(xr, -torch.ones(2, 2), torch.ones(2, 2), goal[:1])


# -- gradients ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("env", ZOO_ENVS)
def test_every_parameter_receives_a_gradient(name, env):
    """The paper's architectures on a batch of expert data: the loss reaches every weight."""
    p = policies.make(name, env)
    loss = p.loss(batch_of(env, rows=20))
    loss.backward()
    for key, param in p.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), key
        assert param.grad.abs().sum() > 0, key


@pytest.mark.parametrize("name", ["reflexnet", "riccatinet", "rnn"])
def test_bounds_input_option(name):
    p = small(name, "pendulum", bounds_input=True)
    x, _ = states("pendulum", 3)
    with torch.no_grad():
        a = p.plan(x, -torch.ones(3, 1), torch.ones(3, 1))
        b = p.plan(x, -torch.ones(3, 1), 2 * torch.ones(3, 1))
    assert not torch.equal(a, b)
    p.loss(batch_of("pendulum", rows=10)).backward()
    assert all(q.grad is not None for q in p.parameters())


# -- acting in envs -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("env", ["pendulum", "reacher"])
def test_act_runs_whole_episodes_without_a_violation(name, env):
    p = small(name, env)
    env_id = system(env).env_id
    lo, hi = system(env).bounds_ood
    single = gym.make(env_id, constraint_mode="raise")
    obs, _ = single.reset(seed=1, options={"u_bounds": (lo + 0.1, hi)})  # asymmetric
    steps = 0
    while True:
        a = p.act(obs)
        assert (a >= obs["u_lower"]).all() and (a <= obs["u_upper"]).all()
        obs, _, terminated, truncated, info = single.step(a)
        assert info["constraint_violation"] == 0.0
        steps += 1
        if terminated or truncated:
            break
    assert steps == system(env).max_episode_steps
    single.close()
    # float64 observations: the actions lie in the episode's boxes exactly
    vec = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point",
                       constraint_mode="raise", max_episode_steps=30, obs_dtype="float64")
    m = system(env).n_ctrl
    boxes = (np.array([[-0.2] * m, [-1.0] * m, [0.1] * m]), np.array([[0.9] * m, [-0.5] * m,
                                                                       [0.3] * m]))
    obs, _ = vec.reset(seed=2, options={"u_bounds": boxes})
    for _ in range(30):
        a = p.act(obs)
        assert a.shape == (3, m) and a.dtype == np.float32
        assert ((a >= boxes[0]) & (a <= boxes[1])).all()
        obs, _, _, _, info = vec.step(a)
        assert (info["constraint_violation"] == 0.0).all()
    vec.close()


def test_act_is_the_first_control_of_a_fresh_plan():
    p = small("kcpo", "pendulum")
    env = gym.make("KCPO/Pendulum-v0", obs_dtype="float64")
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        u = p.plan(torch.from_numpy(obs["state"][None]), obs["u_lower"][None],
                   obs["u_upper"][None])
    assert np.array_equal(p.act(obs), u[0, 0].numpy())


# -- checkpoints ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTINS)
def test_save_load_gives_bit_identical_plans(tmp_path, name):
    p = small(name, "reacher", horizon=6, seed=5)
    with torch.no_grad():  # weights that are not the initial ones
        for q in p.parameters():
            q.add_(0.01 * torch.randn_like(q))
    p.dataset_id = "reacher/boxddp-T10-v0"
    path = p.save(tmp_path / "p.safetensors")
    q = policies.load(path)
    assert type(q) is type(p) and q.horizon == 6 and q.config == p.config
    assert q.dataset_id == "reacher/boxddp-T10-v0" and q.seed == 5
    x, goal = states("reacher", 8)
    lo, hi = -torch.rand(8, 2) - 0.1, torch.rand(8, 2) + 0.1
    with torch.no_grad():
        assert torch.equal(p.plan(x, lo, hi, goal), q.plan(x, lo, hi, goal))
    meta = policies.read_metadata(path)
    assert meta["format"] == "kcpo-gym-policy" and meta["format_version"] == 2
    assert meta["policy"] == name and meta["env_id"] == "KCPO/Reacher-v0"
    assert {"kcpo_gym", "torch", "numpy"} <= set(meta["versions"])
    # the same weights and metadata give the same bytes; nothing is left beside the file
    again = p.save(tmp_path / "again.safetensors")
    assert again.read_bytes() == path.read_bytes()
    assert sorted(f.name for f in tmp_path.iterdir()) == ["again.safetensors", "p.safetensors"]


def test_float16_storage_stays_close(tmp_path):
    p = policies.make("kcpo", "pendulum")
    q = policies.load(p.save(tmp_path / "h.safetensors", weights_dtype="float16"))
    assert q.dtype == torch.float32
    assert (tmp_path / "h.safetensors").stat().st_size < 0.6 * p.save(
        tmp_path / "f.safetensors").stat().st_size
    x, _ = states("pendulum", 20)
    lo, hi = -2 * torch.ones(20, 1), 2 * torch.ones(20, 1)
    with torch.no_grad():
        assert (p.plan(x, lo, hi) - q.plan(x, lo, hi)).abs().max() < 1e-2


def test_integer_encodings(tmp_path):
    from kcpo_gym.policies.checkpoint import decode, encode, stored_value

    w = torch.randn(7, 5) * torch.logspace(-3, 2, 7)[:, None]  # rows of very different scales
    back = stored_value(w, "int16")
    assert ((back - w).abs() <= w.abs().amax(1, keepdim=True) / 32767).all()
    assert ((back - w).abs() / w.abs().amax(1, keepdim=True)).max() < \
        ((w.half().float() - w).abs() / w.abs().amax(1, keepdim=True)).max()
    assert torch.equal(stored_value(torch.zeros(3), "int16"), torch.zeros(3))
    fine = stored_value(w, "int24")
    assert ((fine - w).abs() / w.abs().amax(1, keepdim=True)).max() < 3e-7
    parts = encode("w", w, "int24")
    assert {k: t.dtype for k, t in parts.items()} == {
        "w::int24hi": torch.int16, "w::int24lo": torch.uint8, "w::scale": torch.float32}
    with pytest.raises(ValueError, match="low bytes"):
        decode({"w::int24hi": parts["w::int24hi"], "w::scale": parts["w::scale"]})
    stored = encode("b", torch.randn(4), "int16")
    assert sorted(stored) == ["b::int16", "b::scale"] and stored["b::int16"].dtype == torch.int16
    with pytest.raises(ValueError, match="scale"):
        decode({"b::int16": stored["b::int16"]})
    p = small("kcpo", "pendulum")
    for encoding in ("int16", "int24"):
        q = policies.load(p.save(tmp_path / "q.safetensors", weights_dtype=encoding))
        assert policies.read_metadata(tmp_path / "q.safetensors")["weights_dtype"] == encoding
        for k, v in p.state_dict().items():
            assert torch.equal(q.state_dict()[k], stored_value(v, encoding)), k


def test_mixed_storage(tmp_path):
    p = small("reflexnet", "pendulum")
    q = policies.load(p.save(tmp_path / "m.safetensors", weights_dtype={"net.0.weight": "float16"}))
    assert policies.read_metadata(tmp_path / "m.safetensors")["weights_dtype"] == "mixed"
    assert torch.equal(q.net[0].weight, p.net[0].weight.half().float())
    assert torch.equal(q.net[2].weight, p.net[2].weight)
    with pytest.raises(ValueError, match="lacks"):
        p.save(tmp_path / "x.safetensors", weights_dtype={"nope": "float16"})
    with pytest.raises(ValueError, match="weights_dtype"):
        p.save(tmp_path / "x.safetensors", weights_dtype="int8")


def _with_metadata(path, meta):
    from safetensors.torch import save_file

    from kcpo_gym.policies.checkpoint import checkpoint_sha256

    tensors = {"w": torch.zeros(2)}
    meta = {**meta, "sha256": checkpoint_sha256(meta, tensors)}
    save_file(tensors, str(path), metadata={"kcpo_gym": json.dumps(meta)})
    return path


def test_bad_checkpoints_are_refused_naming_the_file(tmp_path):
    good = small("reflexnet", "pendulum").save(tmp_path / "good.safetensors")
    meta = policies.read_metadata(good)
    CheckpointError = policies.CheckpointError
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.safetensors.*not a kcpo-gym"):
        policies.load(junk)
    foreign = tmp_path / "foreign.safetensors"
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="foreign.safetensors.*without kcpo-gym metadata"):
        policies.load(foreign)
    future = _with_metadata(tmp_path / "future.safetensors", {**meta, "format_version": 3})
    with pytest.raises(CheckpointError, match="future.safetensors.*newer"):
        policies.load(future)
    other = _with_metadata(tmp_path / "other.safetensors", {**meta, "format": "something"})
    with pytest.raises(CheckpointError, match="other.safetensors.*not a kcpo-gym"):
        policies.load(other)
    data = bytearray(good.read_bytes())
    header = struct.unpack("<Q", data[:8])[0]
    data[8 + header + 100] ^= 0xFF  # a flipped byte in the weights
    flipped = tmp_path / "flipped.safetensors"
    flipped.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="flipped.safetensors.*sha256"):
        policies.load(flipped)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match="truncated.safetensors"):
        policies.load(truncated)
    unknown = _with_metadata(tmp_path / "unknown.safetensors", {**meta, "policy": "nope"})
    with pytest.raises(CheckpointError, match="unknown.safetensors.*nope"):
        policies.load(unknown)
    with pytest.raises(FileNotFoundError):
        policies.load(tmp_path / "missing.safetensors")


def test_a_failed_save_leaves_nothing(tmp_path, monkeypatch):
    import safetensors.torch

    p = small("reflexnet", "pendulum")
    target = p.save(tmp_path / "p.safetensors")
    before = target.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", broken)
    with torch.no_grad():
        next(p.parameters()).add_(1.0)
    with pytest.raises(OSError, match="disk full"):
        p.save(target)
    assert target.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["p.safetensors"]


def test_koopman_operator_is_block_diagonal_scaled_rotations():
    """Each 2x2 block of A is r_k R(b_k dt) with r_k = exp(κ tanh(a_k dt / κ)): the growth per
    step stays in [e^-κ, e^κ] however far the unconstrained a_k is driven (κ = 0.5)."""
    p = small("kcpo", "cartpole-swingup")
    m = p.model
    kappa, z = m.max_log_growth, m.latent_dim
    assert kappa == 0.5 and z == 8
    head = m.dynamics_net[-1]  # its output is (a_k, b_k) per block
    x = torch.randn(3, 5)

    def check(A, a, b):
        """A [N, z, z] block-diagonal of r R(b dt), |λ| = r within [e^-κ, e^κ]."""
        A = A.detach().double()
        eig = torch.linalg.eigvals(A).abs()  # per step, one pair per block
        assert eig.max() <= math.exp(kappa) * (1 + 1e-6), f"|λ| = {eig.max():.6g} > e^κ"
        assert eig.min() >= math.exp(-kappa) * (1 - 1e-6), f"|λ| = {eig.min():.6g} < e^-κ"
        off = A.clone()
        for i in range(z // 2):
            off[:, 2 * i:2 * i + 2, 2 * i:2 * i + 2] = 0
        assert (off == 0).all()
        r = torch.exp(kappa * torch.tanh(a.double() * m.dt / kappa))
        for i in range(z // 2):
            block = A[:, 2 * i:2 * i + 2, 2 * i:2 * i + 2]
            assert (block[:, 0, 0] == block[:, 1, 1]).all()  # a rotation-scaling
            assert (block[:, 0, 1] == -block[:, 1, 0]).all()
            radius = torch.hypot(block[:, 0, 0], block[:, 1, 0])
            torch.testing.assert_close(radius, r[:, i], rtol=1e-6, atol=0)
            angle = (b[:, i] * m.dt).double()  # the angle as the model rounds it
            torch.testing.assert_close(block[:, 1, 0], radius * torch.sin(angle), rtol=1e-5,
                                       atol=1e-6)
        return eig

    with torch.no_grad():
        at_init = m.problem(x).A, *m.dynamics_net(x).view(3, z // 2, 2).unbind(-1)
        # a driven to ±1e3 (and small), b arbitrary: the head reads them out as its bias
        head.weight.zero_()
        head.bias.copy_(torch.tensor([1e3, 1e3, -1e3, -2.0, 1e-2, 0.5, -3.0, 0.0]))
        ab = m.dynamics_net(x).view(3, z // 2, 2)
        assert (ab[..., 0] == head.bias[0::2]).all()
        eig = check(m.problem(x).A, *ab.unbind(-1))
        # the bounds are reached at the extremes: |λ| = e^κ for a = 1e3, e^-κ for a = -1e3
        assert eig.max() == pytest.approx(math.exp(kappa), rel=1e-6)
        assert eig.min() == pytest.approx(math.exp(-kappa), rel=1e-6)
        # every raw parameter of the dynamics net at ±1e3: |a| ~ 1e9, still within the bound
        gen = torch.Generator().manual_seed(0)
        for param in m.dynamics_net.parameters():
            param.copy_(1e3 * (2 * torch.randint(0, 2, param.shape, generator=gen) - 1))
        ab = m.dynamics_net(x).view(3, z // 2, 2)
        assert ab[..., 0].abs().min() > 1e3 and torch.isfinite(ab).all()
        check(m.problem(x).A, *ab.unbind(-1))
    check(*at_init)  # and the blocks of the freshly initialised net
    C = m.problem(x).C.detach().double()
    assert torch.linalg.eigvalsh(C).min() > -1e-5
    assert torch.linalg.eigvalsh(C[:, 8:, 8:]).min() >= 0.9 * m.cost_floor
