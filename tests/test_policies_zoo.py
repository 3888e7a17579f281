"""The zoo (resolution cache -> shipped -> remote -> train, identical rebuilds), ``resolve``,
and a plug-in distribution installed at test time."""

from __future__ import annotations

import importlib
import json
import sys

import numpy as np
import pytest
import torch
from plugin_support import install_plugin

import kcpo_gym  # noqa: F401 - registers the envs
from kcpo_gym import policies
from kcpo_gym.core.files import sha256_file
from kcpo_gym.policies import zoo

ID = "reflexnet/pendulum-T10-v0"


@pytest.fixture
def places(tmp_path, monkeypatch):
    """An empty cache and an empty shipped zoo folder."""
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    monkeypatch.setattr(zoo, "shipped_dir", lambda: shipped)
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    return shipped


def test_ids():
    e = zoo.parse_zoo_id("kcpo/cartpole-swingup-T20-v0")
    assert e == ("kcpo", "KCPO/CartpoleSwingUp-v0", 20)
    assert e.file == "kcpo_cartpole-swingup-T20-v0.safetensors"
    assert e.dataset_id == "cartpole-swingup/boxddp-T20-v0"
    assert zoo.zoo_id("rnn", "KCPO/Reacher-v0") == "rnn/reacher-T10-v0"
    with pytest.raises(zoo.ZooError, match="bad zoo id"):
        zoo.parse_zoo_id("kcpo-pendulum")
    assert len(zoo.default_ids()) == 16


def test_rebuild_gives_identical_weights_and_files(places, tmp_path):
    a = zoo.build([ID], epochs=2, publish=tmp_path / "a", progress=False)[ID]
    b = zoo.build([ID], epochs=2, publish=tmp_path / "b", progress=False)[ID]
    assert a["sha256"] == b["sha256"] == sha256_file(tmp_path / "a" / a["file"])
    assert a["dataset_id"] == "pendulum/boxddp-T10-v0" and len(a["dataset_sha256"]) == 64
    assert a["weights_dtype"] in ("int16", "float32", "mixed") and a["epochs"] == 2
    assert 0.5 < a["compact_share"] <= 1.0  # most of a ReflexNet fits in two bytes a weight
    assert a["compact_plan_difference"] <= zoo.PLAN_TOLERANCE
    assert a["size"] < 0.6 * 4 * sum(v.numel() for v in policies.make(
        "reflexnet", "pendulum").state_dict().values())
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["format"] == "kcpo-gym-zoo" and list(manifest["policies"]) == [ID]
    assert set(a["metrics"]) >= {"mse_test", "mse_test_ood", "max_violation"}
    assert a["metrics"]["max_violation"] == 0.0


def test_resolution_order(places, tmp_path, monkeypatch):
    entry = zoo.build([ID], epochs=1, publish=places, progress=False)[ID]
    shipped_file = places / entry["file"]
    p = policies.load_pretrained("reflexnet", "pendulum")
    assert p.name == "reflexnet" and p.dataset_id == "pendulum/boxddp-T10-v0"
    # the stored (partly two-byte) weights plan within the tolerance of the trained float32 ones
    trained = policies.make("reflexnet", "pendulum")
    policies.fit(trained, "pendulum/boxddp-T10-v0", epochs=1, progress=False)
    from kcpo_gym.data import load as load_dataset
    from kcpo_gym.leaderboard.metrics import plan_split

    test = load_dataset("pendulum/boxddp-T10-v0")["test"]
    assert np.abs(plan_split(p, test) - plan_split(trained, test)).max() <= \
        zoo.PLAN_TOLERANCE
    x = torch.tensor([[1.0, 0.0, 0.3]])
    with torch.no_grad():
        reference = p.plan(x, -torch.ones(1, 1), torch.ones(1, 1))
    # a damaged shipped copy is skipped (warning); with no remote, resolution fails
    good = shipped_file.read_bytes()
    shipped_file.write_bytes(good[:-10] + b"0123456789")
    with pytest.warns(RuntimeWarning, match="skipping the shipped copy"), \
            pytest.raises(zoo.ZooError, match="not found; tried"):
        policies.load_pretrained("reflexnet", "pendulum")
    # a remote (file:// or a folder) serves the file into the cache
    remote = tmp_path / "remote"
    remote.mkdir()
    (remote / entry["file"]).write_bytes(good)
    monkeypatch.setenv("KCPO_GYM_REMOTE", remote.as_uri())
    with pytest.warns(RuntimeWarning):
        q = policies.load_pretrained("reflexnet", "pendulum")
    cached = zoo.cache_dir() / entry["file"]
    assert cached.read_bytes() == good
    with torch.no_grad():
        assert torch.equal(q.plan(x, -torch.ones(1, 1), torch.ones(1, 1)), reference)
    # now the cache answers first (no warning, no remote needed)
    monkeypatch.delenv("KCPO_GYM_REMOTE")
    assert policies.load_pretrained("reflexnet", "KCPO/Pendulum-v0").name == "reflexnet"


def test_unknown_policy_names_are_refused(places):
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        policies.load_pretrained("nope", "pendulum")


def test_train_true_builds_locally(places, monkeypatch):
    with pytest.raises(zoo.ZooError, match="not in the zoo manifest.*train=True"):
        policies.load_pretrained("reflexnet", "pendulum")
    monkeypatch.setattr(zoo, "DEFAULT_EPOCHS", 1)
    p = policies.load_pretrained("reflexnet", "pendulum", train=True)
    trained = zoo.cache_dir() / "trained" / "reflexnet_pendulum-T10-v0.safetensors"
    assert trained.is_file() and p.dataset_id == "pendulum/boxddp-T10-v0"
    assert policies.load_pretrained("reflexnet", "pendulum").name == "reflexnet"  # found now


def test_resolve(places, tmp_path):
    from kcpo_gym.policies import ExpertPolicy, FeedbackController, RandomPolicy

    assert isinstance(policies.resolve("controller", "pendulum"), FeedbackController)
    assert isinstance(policies.resolve("random", "pendulum", seed=3), RandomPolicy)
    assert isinstance(policies.resolve("expert", "pendulum"), ExpertPolicy)
    path = policies.make("rnn", "reacher", hidden_dim=4).save(tmp_path / "r.safetensors")
    assert policies.resolve(str(path), "reacher").name == "rnn"
    with pytest.raises(ValueError, match="cannot act in KCPO/Pendulum-v0"):
        policies.resolve(str(path), "pendulum")
    zoo.build([ID], epochs=1, publish=places, progress=False)
    assert policies.resolve("reflexnet", "pendulum").name == "reflexnet"
    assert policies.resolve(ID, "pendulum").name == "reflexnet"
    with pytest.raises(ValueError, match="expected controller, random, expert"):
        policies.resolve("nonsense", "pendulum")


# -- plug-ins -------------------------------------------------------------------------------------
PLUGIN = '''
import torch
from kcpo_gym.policies import Policy
from kcpo_gym.policies.base import squash_into_box


class LinearPolicy(Policy):
    """A plug-in: one linear layer from the initial state to the plan."""

    name = "tinylinear"

    def __init__(self, env_id, horizon=10, scale=1.0):
        super().__init__(env_id, horizon)
        self.layer = torch.nn.Linear(self.input_dim, self.horizon * self.n_ctrl)
        self.scale = float(scale)
        self._config = {"scale": self.scale}

    def _plan(self, x_init, u_lower, u_upper, goal):
        y = self.scale * self.layer(self.network_input(x_init, goal))
        return squash_into_box(y.view(-1, self.horizon, self.n_ctrl), u_lower, u_upper)
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A distribution ``tiny-plugin`` with an entry point in ``kcpo_gym.policies``, on a
    temporary ``sys.path`` entry (as ``pip install --target`` would leave it)."""
    site = tmp_path / "site"
    install_plugin(site, "tiny_plugin", PLUGIN,
                   "[kcpo_gym.policies]\ntinylinear = tiny_plugin:LinearPolicy\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    yield "tinylinear"
    sys.modules.pop("tiny_plugin", None)


def test_a_plugin_is_listed_made_trained_saved_and_loaded(plugin, tmp_path):
    assert plugin in policies.list_policies()
    assert policies.list_policies() == sorted(policies.list_policies())
    p = policies.make(plugin, "pendulum", seed=1, scale=0.5)
    assert type(p).__module__ == "tiny_plugin" and p.config == {"scale": 0.5}
    history = policies.fit(p, "pendulum/boxddp-T10-v0", epochs=2, progress=False)
    assert len(history) == 2 and np.isfinite(history[-1]["val_mse"])
    q = policies.load(p.save(tmp_path / "plugin.safetensors"))
    assert type(q).__name__ == "LinearPolicy" and q.config == {"scale": 0.5}
    x = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    lo, hi = torch.tensor([[-0.5], [-2.0]]), torch.tensor([[0.1], [0.3]])
    with torch.no_grad():
        u = q.plan(x, lo, hi)
        assert torch.equal(u, p.plan(x, lo, hi))
    assert ((u >= lo[:, None]) & (u <= hi[:, None])).all()


def test_a_plugin_that_is_not_a_policy_is_refused(tmp_path, monkeypatch):
    site = tmp_path / "site"
    (site / "bad_plugin").mkdir(parents=True)
    (site / "bad_plugin" / "__init__.py").write_text("class NotAPolicy:\n    pass\n")
    info = site / "bad_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: bad-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[kcpo_gym.policies]\nnotapolicy = bad_plugin:NotAPolicy\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    try:
        assert "notapolicy" in policies.list_policies()
        with pytest.raises(TypeError, match="not a subclass"):
            policies.make("notapolicy", "pendulum")
    finally:
        sys.modules.pop("bad_plugin", None)


# -- the shipped zoo ------------------------------------------------------------------------------
def test_the_shipped_zoo_is_complete_verified_and_honest():
    """All 16 default ids ship; each file matches its manifest entry, loads, plans inside the
    test boxes, and gives the recorded imitation MSE (up to the plan tolerance of its compact
    storage); datasets/ + zoo/ stay under 30 MB."""
    from pathlib import Path

    from kcpo_gym.data import load as load_dataset
    from kcpo_gym.leaderboard.metrics import imitation_metrics

    entries = zoo.read_manifest()
    assert sorted(entries) == sorted(zoo.default_ids())
    for key, e in entries.items():
        path = zoo.shipped_dir() / e["file"]
        assert path.stat().st_size == e["size"] and sha256_file(path) == e["sha256"], key
        p = policies.load(path)
        assert (p.name, p.env_id, p.horizon) == tuple(zoo.parse_zoo_id(key))
        dataset = load_dataset(e["dataset_id"])
        assert sha256_file(dataset.path) == e["dataset_sha256"], f"{key}: dataset changed"
        m = imitation_metrics(p, dataset)
        assert m["max_violation"] == 0.0
        tol = zoo.PLAN_TOLERANCE
        for split in ("mse_test", "mse_test_ood"):
            recorded = e["metrics"][split]
            assert abs(m[split] - recorded) <= 2 * np.sqrt(recorded) * tol + tol**2, (key, split)
    root = Path(__file__).resolve().parents[1]
    total = sum(f.stat().st_size for d in ("datasets", "zoo") for f in (root / d).iterdir()
                if f.is_file())
    assert total < 30e6, f"datasets/ + zoo/ hold {total / 1e6:.1f} MB"


# -- the hf:// remote ---------------------------------------------------------------------------
def test_a_checkpoint_by_name_through_the_hub_remote(tmp_path, monkeypatch):
    """``zoo stage`` writes the model repo (checkpoint + cards that parse); the Hub on loopback
    serves it; ``load_pretrained`` by name fetches the checkpoint at the pinned commit into the
    cache, sha256-checked; a branch is refused, a tampered copy leaves nothing."""
    from hub_server import LoopbackHub, point_at
    from huggingface_hub import ModelCard

    from kcpo_gym.data import ChecksumError
    from kcpo_gym.data.hub import ZOO_REPO

    key = "kcpo/pendulum-T10-v0"
    entry = zoo.read_manifest()[key]
    staged = tmp_path / "staged"
    board = zoo._PACKAGE_DIR / "_leaderboards" / "paper-T10" / "leaderboard.json"
    zoo.stage(staged, [key], board=board)
    card = ModelCard.load(staged / "kcpo" / "pendulum-T10-v0" / "README.md")
    assert card.data.license == "mit" and card.data.library_name == "kcpo-gym"
    names = {r.metric_name for r in card.data.eval_results}
    assert "mse_test (this checkpoint)" in names
    assert "closed_loop_score_test (board mean over 10 seeds)" in names
    assert ModelCard.load(staged / "README.md").data.model_name == "kcpo-gym zoo"
    # no shipped checkpoint: only the manifest
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / "manifest.json").write_text((zoo.shipped_dir() / "manifest.json").read_text())
    monkeypatch.setattr(zoo, "shipped_dir", lambda: shipped)
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    with LoopbackHub({("model", ZOO_REPO): staged}, lifetime=120) as hub:
        refused = point_at(monkeypatch, hub)
        commit = hub.commit("model", ZOO_REPO)
        with pytest.raises(ValueError, match="'main' is not a 40-hex commit"):
            policies.load_pretrained("kcpo", "pendulum", remote=f"hf://{ZOO_REPO}@main")
        hub.faults.tamper.add(entry["hub"]["path"])
        with pytest.raises(ChecksumError, match="nothing was written"):
            policies.load_pretrained("kcpo", "pendulum", remote=f"hf://{ZOO_REPO}@{commit}")
        assert not (zoo.cache_dir() / entry["file"]).exists()
        hub.faults.tamper.clear()
        monkeypatch.setenv("KCPO_GYM_REMOTE", f"hf://{ZOO_REPO}@{commit}")
        p = policies.load_pretrained("kcpo", "pendulum")
        assert sha256_file(zoo.cache_dir() / entry["file"]) == entry["sha256"]
        assert (f"/{ZOO_REPO}/resolve/{commit}/{entry['hub']['path']}"
                in {r[1] for r in hub.requests})
    assert refused == []
    assert p.name == "kcpo" and p.env_id == "KCPO/Pendulum-v0"
