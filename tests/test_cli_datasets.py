"""`kcpo-gym datasets generate` and `export-minari` (Minari round trip)."""

import json

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym.cli import main
from kcpo_gym.core.files import sha256_file
from kcpo_gym.data.minari_export import export_minari
from kcpo_gym.experts import generation
from kcpo_gym.policies import FeedbackController

SMALL = {"train": 6, "val": 3, "test": 3}


@pytest.fixture
def small_protocol(monkeypatch, tmp_path):
    monkeypatch.setattr(generation, "DEFAULT_COUNTS", SMALL)
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    previous = kd.set_generator(None)  # the installed entry point
    yield tmp_path
    kd.set_generator(previous)


def _one(dataset_id):
    """The published recipe of ``dataset_id`` run by the one solver (as it stands it names the
    retired torch solver, which is not run again)."""
    return {**generation.published_parameters(dataset_id), "solver": generation.SOLVER,
            "counts": SMALL}


def test_generate_publish_writes_file_and_manifest(small_protocol, capsys):
    out = small_protocol / "pub"
    # (an id that is not published: a published boxddp id's recipe names the retired solver)
    assert main(["datasets", "generate", "pendulum/boxddp-T7-v0", "--publish", str(out),
                 "--no-progress"]) == 0
    assert "pendulum/boxddp-T7-v0" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["datasets"]["pendulum/boxddp-T7-v0"]
    path = out / entry["file"]
    assert entry["size"] == path.stat().st_size
    assert entry["sha256"] == sha256_file(path)
    assert entry["splits"] == {"train": 6, "val": 3, "test": 3, "val_ood": 3, "test_ood": 3}
    assert entry["bounds"]["ood"] == {"lower": [-1.0], "upper": [1.0]}
    assert entry["stats"]["train"]["converged_fraction"] == 1.0
    kd.manifest.load_manifest(out / "manifest.json")  # validates


def test_generate_user_errors(small_protocol, capsys):
    assert main(["datasets", "generate"]) == 2
    assert main(["datasets", "generate", "pendulum/boxddp-T10-v9"]) == 2  # version not written
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("kcpo-gym: error: ") for line in err), err


def test_generate_seed_and_verify_through_the_cli(small_protocol, capsys):
    out = small_protocol / "pub"
    assert main(["datasets", "generate", "pendulum/boxddp-T10-v0", "--seed", "4", "--publish",
                 str(out), "--no-progress"]) == 0
    path = out / "pendulum_boxddp-T10-seed4-v0.h5"
    with kd.open_dataset(path) as ds:
        assert ds.dataset_id == "pendulum/boxddp-T10-seed4-v0" and ds.metadata["seed"] == 4
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        ["manifest.json", path.name]
    assert main(["datasets", "verify", str(path), "--regenerate", "--no-progress"]) == 0
    assert "regenerate: OK" in capsys.readouterr().out


def test_export_minari_round_trip(small_protocol, capsys):
    import minari

    src = generation.generate_dataset("reacher/boxddp-T10-v0", small_protocol / "r.h5",
                                      parameters=_one("reacher/boxddp-T10-v0"), progress=False)
    assert main(["datasets", "export-minari", str(src), "--episodes", "2", "--steps", "6",
                 "--no-progress"]) == 0
    assert "kcpo-gym/reacher-boxddp-T10-v0" in capsys.readouterr().out
    mds = minari.load_dataset("kcpo-gym/reacher-boxddp-T10-v0")
    assert mds.total_episodes == 4 and mds.total_steps == 24
    with kd.open_dataset(src) as ds:
        episodes = list(mds.iterate_episodes())
        for ep, (split, i) in zip(episodes, [("test", 0), ("test", 1), ("test_ood", 0),
                                             ("test_ood", 1)]):
            s = ds[split]
            np.testing.assert_allclose(ep.observations["state"][0], s["x_init"][i], rtol=1e-6)
            np.testing.assert_allclose(ep.observations["goal"][0], s["goal"][i], rtol=1e-6)
            lo, hi = s["u_lower"][i], s["u_upper"][i]
            assert np.allclose(ep.observations["u_upper"], hi)
            assert (ep.actions >= lo - 1e-6).all() and (ep.actions <= hi + 1e-6).all()
    env = mds.recover_environment()
    assert mds.storage.metadata["algorithm_name"] == "expert (closed loop, receding horizon T=10)"
    assert env.spec.id == "KCPO/Reacher-v0"
    # exists: refused without --force, replaced with it
    assert main(["datasets", "export-minari", str(src), "--episodes", "1", "--steps", "2",
                 "--no-progress"]) == 2
    assert main(["datasets", "export-minari", str(src), "--episodes", "1", "--steps", "2",
                 "--no-progress", "--force"]) == 0
    assert minari.load_dataset("kcpo-gym/reacher-boxddp-T10-v0").total_episodes == 2


def test_export_minari_takes_the_acting_policy(small_protocol):
    import minari

    src = generation.generate_dataset("pendulum/boxddp-T10-v0", small_protocol / "p.h5",
                                      parameters=_one("pendulum/boxddp-T10-v0"),
                                      counts={"train": 2, "val": 2, "test": 2}, progress=False)
    with kd.open_dataset(src) as ds:
        out = export_minari(ds, FeedbackController(ds.env_id), "kcpo-gym/pendulum-fb-v0",
                            splits=["test"], episodes=2, max_episode_steps=5, progress=False)
        assert out.total_episodes == 2 and out.total_steps == 10
        with pytest.raises(ValueError, match="acts in 'KCPO/Reacher-v0'"):
            export_minari(ds, FeedbackController("KCPO/Reacher-v0"), "kcpo-gym/x-v0",
                          progress=False)
        with pytest.raises(TypeError, match="act"):
            export_minari(ds, object(), "kcpo-gym/y-v0", progress=False)
    assert "kcpo-gym/x-v0" not in minari.list_local_datasets()
