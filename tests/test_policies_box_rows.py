"""The rows that read the box (``reflexnet+box``, ``rnn+box``, ``riccatinet+box``): resolvable,
checkpointed, out of the default list, and their plans depend on the box beyond the squash."""

from __future__ import annotations

import pytest
import torch

from kcpo_gym import policies
from kcpo_gym.leaderboard.schema import run_name
from kcpo_gym.policies.base import squash_into_box
from kcpo_gym.policies.registry import BOX_READING_ROWS

ROWS = sorted(BOX_READING_ROWS)


def normalized_positions(policy) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u₀ − lo)/(hi − lo)`` of the plans' first controls from the same states under two
    boxes: a network that only squashes into the box gives the same positions under both (the
    first control: the blind RNN's later steps read the squashed controls fed back)."""
    torch.manual_seed(0)
    n, m = policy.n_state, policy.n_ctrl
    x = torch.randn(5, n, dtype=torch.float64) * 0.3
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in policy.system.bounds_in_dist)
    boxes = [(lo.expand(5, m), hi.expand(5, m)),
             ((0.3 * lo + 0.1 * hi).expand(5, m), (0.9 * hi).expand(5, m))]
    with torch.no_grad():
        out = []
        for a, b in boxes:
            u = policy.plan(x, a, b).to(torch.float64)
            out.append((u[:, 0] - a) / (b - a))
    return out[0], out[1]


def reads_the_box(policy) -> bool:
    first, second = normalized_positions(policy)
    return not torch.allclose(first, second, atol=1e-6, rtol=0.0)


def test_box_rows_are_their_own_rows_out_of_the_default_list():
    assert policies.list_policies() == ["kcpo", "reflexnet", "riccatinet", "rnn"]
    assert set(ROWS) <= set(policies.list_policies(variants=True))
    assert ROWS == ["reflexnet+box", "riccatinet+box", "rnn+box"]
    for row in ROWS:
        cls = policies.policy_class(row)
        assert cls.name == row and issubclass(cls, policies.policy_class(row[:-4]))
    assert run_name("KCPO/Pendulum-v0", "rnn+box", 10, 3) == "pendulum__rnn+box__T10__seed3"


@pytest.mark.parametrize("row", ROWS)
def test_box_row_makes_reads_the_box_and_round_trips(row, tmp_path):
    p = policies.make(row, "pendulum", horizon=4, seed=0)
    assert p.name == row and p.config["bounds_input"] is True
    assert reads_the_box(p)
    blind = policies.make(row[:-4], "pendulum", horizon=4, seed=0)
    assert not reads_the_box(blind)
    path = p.save(tmp_path / "row.safetensors")
    q = policies.load(path)
    assert type(q) is type(p) and q.name == row
    x = torch.zeros(2, p.n_state)
    lo, hi = (torch.as_tensor(b, dtype=torch.float32).expand(2, -1)
              for b in p.system.bounds_in_dist)
    assert torch.equal(p.plan(x, lo, hi), q.plan(x, lo, hi))
    with pytest.raises(ValueError, match="bounds_input"):
        policies.make(row, "pendulum", bounds_input=False)


def test_a_row_whose_input_ignores_the_box_fails_the_check(monkeypatch):
    p = policies.make("reflexnet+box", "pendulum", horizon=4, seed=0)

    def blind_plan(x_init, u_lower, u_upper, goal):  # the box never reaches the network
        features = torch.cat([p.network_input(x_init, goal), torch.zeros_like(u_lower),
                              torch.zeros_like(u_upper)], -1)
        y = p.net(features).view(-1, p.horizon, p.n_ctrl)
        return squash_into_box(y, u_lower, u_upper)

    monkeypatch.setattr(p, "_plan", blind_plan)
    assert not reads_the_box(p)


def test_kcpo_gym_train_takes_a_row_that_reads_the_box(tmp_path, monkeypatch, capsys):
    from kcpo_gym.cli import main
    from kcpo_gym.policies import load

    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    out = tmp_path / "rnn-box.safetensors"
    assert main(["train", "rnn+box", "pendulum", "--epochs", "1",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    policy = load(out)
    assert policy.name == "rnn+box" and policy.config["bounds_input"] is True
