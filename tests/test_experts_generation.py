"""Dataset generation by the protocol: schema, OOD twins, determinism, resume, registry hook,
ids and seeds, concurrent generators."""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym.data import cli
from kcpo_gym.data.manifest import make_entry, write_manifest
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, generation
from kcpo_gym.experts.generation import (
    dataset_id_for,
    default_dataset_ids,
    generate_dataset,
    generate_splits,
    resolve_dataset_id,
)

SMALL = {"train": 12, "val": 4, "test": 4}


def _one(dataset_id):
    """The published recipe of ``dataset_id`` run by the one solver (the recipe itself names
    the retired torch solver, which is not run again)."""
    return {**generation.published_parameters(dataset_id), "solver": generation.SOLVER}


PEND = _one("pendulum/boxddp-T10-v0")


def _leftovers(directory):
    """Everything in ``directory`` but datasets and lock files."""
    return sorted(p.name for p in directory.iterdir()
                  if not (p.name.endswith(".h5") or p.name.endswith(".lock")))


def test_dataset_ids():
    assert dataset_id_for("KCPO/CartpoleSwingUp-v0") == "cartpole-swingup/boxddp-T10-v0"
    assert dataset_id_for("KCPO/Pendulum-v0", 20, seed=5) == "pendulum/boxddp-T20-seed5-v0"
    assert resolve_dataset_id("differential-drive/boxddp-T20-v0") == \
        ("KCPO/DifferentialDrive-v0", 20, 0)
    assert resolve_dataset_id("reacher/boxddp-T7-seed3-v0") == ("KCPO/Reacher-v0", 7, 3)
    assert default_dataset_ids() == kd.registry.default_dataset_ids()
    # every analytic env (v0 and v1 of the differential drive are two envs) at T=10 and T=20
    assert len(default_dataset_ids()) == 10 and "pendulum/boxddp-T10-v0" in default_dataset_ids()
    assert "differential-drive-v1/boxddp-T20-v0" in default_dataset_ids()
    for bad in ("pendulum/boxddp-T0-v0", "pendulum/boxddp-T10-v1", "nope/boxddp-T10-v0",
                "pendulum/other-T10-v0", "pendulum/boxddp-T10-seed0-v0", 3):
        with pytest.raises(ValueError, match="dataset_id"):
            resolve_dataset_id(bad)


def test_protocol_draws_train_val_test_from_one_stream():
    env_system = system("KCPO/Pendulum-v0")
    states = generation.draw_initial_states("KCPO/Pendulum-v0", 0, SMALL)
    rng = np.random.default_rng(0)
    for split, n in SMALL.items():
        np.testing.assert_array_equal(states[split][0], env_system.sample_initial_states(n, rng))


def test_generate_writes_a_valid_dataset_with_ood_twins(tmp_path):
    path = generate_dataset("reacher/boxddp-T10-v0", tmp_path / "r.h5", counts=SMALL,
                            parameters=_one("reacher/boxddp-T10-v0"), progress=False)
    assert not (tmp_path / "r.h5.parts").exists() and _leftovers(tmp_path) == []
    env_system = system("KCPO/Reacher-v0")
    with kd.open_dataset(path) as ds:
        assert ds.counts == {"train": 12, "val": 4, "test": 4, "val_ood": 4, "test_ood": 4}
        assert ds.metadata["expert"]["name"] == "BoxDDPExpert"
        assert ds.metadata["expert"]["parameters"]["tol"] == 1e-3
        for twin in ("val", "test"):
            a, b = ds[twin], ds[f"{twin}_ood"]
            np.testing.assert_array_equal(a["x_init"], b["x_init"])
            np.testing.assert_array_equal(a["goal"], b["goal"])
            assert (a["u_upper"] == env_system.bounds_in_dist[1]).all()
            assert (b["u_upper"] == env_system.bounds_ood[1]).all()
        for name in ds.splits:
            s = ds[name]
            x, u = s["x"], s["u"]
            assert x.shape == (s.n_samples, 11, 4) and u.shape == (s.n_samples, 10, 2)
            for t in range(10):
                np.testing.assert_allclose(x[:, t + 1], env_system.dynamics(x[:, t], u[:, t]),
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
        generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, parameters=PEND,
                         progress=False)
    assert not target.exists()
    parts = list((tmp_path / "p.h5.parts").rglob("*.npz"))
    assert len(parts) == 2
    assert not list((tmp_path / "p.h5.parts").rglob("*.tmp*"))  # checkpoints are complete
    calls.clear()
    kill_at[0] = None
    generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, parameters=PEND,
                     progress=False)
    # 12 train (3 chunks of 4) + 4 val + 4 val_ood + 4 test + 4 test_ood = 7 chunks, 2 reused
    assert len(calls) == 5
    monkeypatch.undo()
    fresh = generate_splits("KCPO/Pendulum-v0", counts=SMALL, progress=False)
    with kd.open_dataset(target) as ds:
        np.testing.assert_allclose(ds["train"]["u"], fresh["train"]["u"], atol=1e-12)


def test_registry_generate_hook(tmp_path, monkeypatch):
    shipped = tmp_path / "shipped"
    src = generate_dataset("pendulum/boxddp-T10-v0", tmp_path / "src.h5", counts=SMALL,
                           parameters=PEND, progress=False)
    key, entry = make_entry(src, published=False)
    entry["file"] = "pendulum_boxddp-T10-v0.h5"
    shipped.mkdir()
    write_manifest(shipped / "manifest.json", {"format": "kcpo-gym-manifest",
                                               "manifest_version": 1, "datasets": {key: entry}})
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    monkeypatch.setattr(kd.registry, "shipped_dirs", lambda: [shipped])
    monkeypatch.setattr(generation, "DEFAULT_COUNTS", SMALL)
    kd.set_generator(None)  # the entry point
    with pytest.raises(kd.DatasetNotFoundError):
        kd.load(key)
    ds = kd.load(key, generate=True)
    assert ds.source == "generated" and ds.counts["train"] == 12
    np.testing.assert_allclose(ds["train"]["u"], kd.open_dataset(src)["train"]["u"], atol=1e-12)


def test_seeded_ids_generate_their_seed(tmp_path):
    a = generate_dataset("pendulum/boxddp-T10-seed3-v0", tmp_path / "a.h5", counts=SMALL,
                         progress=False)
    with kd.open_dataset(a) as ds:
        assert ds.metadata["seed"] == 3 and ds.dataset_id == "pendulum/boxddp-T10-seed3-v0"
        states = generation.draw_initial_states("KCPO/Pendulum-v0", 3, SMALL)
        np.testing.assert_array_equal(ds["train"]["x_init"], states["train"][0])
        assert not np.array_equal(
            ds["train"]["x_init"],
            generation.draw_initial_states("KCPO/Pendulum-v0", 0, SMALL)["train"][0])


def test_failed_checkpoint_write_leaves_nothing_behind(tmp_path, monkeypatch):
    """Chunk checkpoints go through the atomic writer: a write that fails midway leaves no
    temporary file in the parts folder, and the finished chunks stay readable."""
    real_savez = np.savez
    calls = []

    def savez(fh, **arrays):
        calls.append(1)
        if len(calls) == 2:
            fh.write(b"half a chunk")
            raise OSError("disk full (simulated)")
        real_savez(fh, **arrays)

    monkeypatch.setattr(np, "savez", savez)
    monkeypatch.setattr(generation, "generate_splits",
                        lambda *a, **k: generate_splits(*a, **{**k, "chunk_size": 4}))
    target = tmp_path / "p.h5"
    with pytest.raises(OSError, match="simulated"):
        generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, parameters=PEND,
                         progress=False)
    parts = tmp_path / "p.h5.parts"
    assert sorted(p.name for p in parts.rglob("*") if p.is_file()) == ["train-0000.npz"]
    monkeypatch.setattr(np, "savez", real_savez)
    generate_dataset("pendulum/boxddp-T10-v0", target, counts=SMALL, parameters=PEND,
                     progress=False)
    assert not parts.exists() and _leftovers(tmp_path) == []


def test_unreadable_checkpoint_is_solved_again(tmp_path, monkeypatch):
    monkeypatch.setattr(generation, "generate_splits",
                        lambda *a, **k: generate_splits(*a, **{**k, "chunk_size": 4}))
    parts = tmp_path / "p.h5.parts"
    real_plan = BoxDDPExpert.plan
    calls = []

    def killed_after_two(self, *args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_plan(self, *args, **kw)

    monkeypatch.setattr(BoxDDPExpert, "plan", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset("pendulum/boxddp-T10-v0", tmp_path / "p.h5", counts=SMALL,
                         parameters=PEND, progress=False)
    monkeypatch.setattr(BoxDDPExpert, "plan", real_plan)
    first = next(parts.rglob("train-0000.npz"))
    first.write_bytes(first.read_bytes()[:100])  # damaged on disk
    path = generate_dataset("pendulum/boxddp-T10-v0", tmp_path / "p.h5", counts=SMALL,
                            parameters=PEND, progress=False)
    fresh = generate_splits("KCPO/Pendulum-v0", counts=SMALL, progress=False)
    with kd.open_dataset(path) as ds:
        np.testing.assert_allclose(ds["train"]["u"], fresh["train"]["u"], atol=1e-12)


_CONCURRENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from kcpo_gym.experts import generation
    from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert

    target, go, ready, delay = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), \\
        float(sys.argv[4])
    real_splits, real_plan = generation.generate_splits, BoxDDPExpert.plan
    generation.generate_splits = lambda *a, **k: real_splits(*a, **{**k, "chunk_size": 2})

    def plan(self, *args, **kw):
        time.sleep(delay)  # the slow process is still planning when the other one finishes
        return real_plan(self, *args, **kw)

    BoxDDPExpert.plan = plan
    ready.touch()
    while not go.exists():
        time.sleep(0.01)
    params = {**generation.published_parameters("pendulum/boxddp-T10-v0"),
              "solver": generation.SOLVER}
    generation.generate_dataset("pendulum/boxddp-T10-v0", target, parameters=params,
                                counts={"train": 8, "val": 4, "test": 4}, progress=False)
    print("done")
""")


def test_two_processes_generating_one_id(tmp_path):
    """Two real processes generate the same file at once: both succeed, one valid file, no
    parts folder or temporary files left (only the lock files)."""
    out = tmp_path / "out"
    out.mkdir()
    target = out / "pendulum_boxddp-T10-v0.h5"
    go = tmp_path / "go"
    procs = []
    for k, delay in enumerate((0.0, 0.25)):
        ready = tmp_path / f"ready{k}"
        procs.append((ready, subprocess.Popen(
            [sys.executable, "-c", _CONCURRENT, str(target), str(go), str(ready), str(delay)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    for ready, proc in procs:
        while not ready.exists():
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.01)
    go.touch()
    for _, proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0 and stdout.strip() == "done", stderr
    assert sorted(p.name for p in out.iterdir() if not p.name.endswith(".lock")) == [target.name]
    fresh = generate_splits("KCPO/Pendulum-v0", counts={"train": 8, "val": 4, "test": 4},
                            progress=False)
    with kd.open_dataset(target) as ds:
        assert ds.counts["train"] == 8
        for split in ds.splits:
            np.testing.assert_allclose(ds[split]["u"], fresh[split]["u"], atol=1e-12)


@pytest.fixture
def small_registry(generating_home, monkeypatch):
    """The real entry-point generator with small counts, an empty home and no manifest."""
    monkeypatch.setattr(generation, "DEFAULT_COUNTS", SMALL)
    return generating_home


def test_load_generates_any_horizon_and_seed(small_registry):
    for dataset_id, horizon, seed in (("cartpole-swingup/boxddp-T6-v0", 6, 0),
                                      ("pendulum/boxddp-T10-seed2-v0", 10, 2)):
        ds = kd.load(dataset_id, generate=True, progress=False)
        assert ds.source == "generated" and ds.horizon == horizon
        assert ds.metadata["seed"] == seed and ds.counts["train"] == SMALL["train"]
        assert ds.path.name == kd.schema.dataset_file_name(dataset_id)
        assert kd.load(dataset_id).path == ds.path


def test_verify_regenerates_with_the_seed_of_the_file(small_registry, capsys):
    path = generate_dataset("pendulum/boxddp-T10-seed3-v0", small_registry / "s.h5",
                            progress=False)
    assert cli.main(["datasets", "verify", str(path), "--regenerate", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "regenerate: OK" in out and "verify: OK" in out, out


def test_a_recipe_of_the_retired_solver_is_not_run_again(tmp_path, monkeypatch, capsys):
    """The published boxddp files were made by the retired torch Box-DDP (their recipes record
    no solver): their recipes are not run again, since the one solver would write other bits
    under their ids. The generator, the registry's generate fallback and the CLI each refuse
    in one line naming the command that fetches the file; a recipe naming the one solver runs,
    and new files record it."""
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    published = generation.published_parameters("pendulum/boxddp-T20-v0")
    assert "solver" not in published
    for params in (None, published, {**published, "solver": generation.RETIRED_SOLVER}):
        with pytest.raises(kd.GeneratorUnavailableError,
                           match="retired torch Box-DDP.*kcpo-gym datasets download "
                                 "pendulum/boxddp-T20-v0"):
            generate_dataset("pendulum/boxddp-T20-v0", tmp_path / "x.h5", parameters=params,
                             counts=SMALL, progress=False)
    with pytest.warns(UserWarning, match="generating it"), \
            pytest.raises(kd.GeneratorUnavailableError, match="datasets download"):
        kd.load("pendulum/boxddp-T20-v0", remote=(tmp_path / "nowhere").as_uri(),
                generate=True)
    assert cli.main(["datasets", "generate", "pendulum/boxddp-T20-v0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "kcpo-gym datasets download" in err, err
    assert not (tmp_path / "x.h5").exists()
    # verify re-certifies the shipped file and says why it does not regenerate it
    assert cli.main(["datasets", "verify", "pendulum/boxddp-T10-v0", "--regenerate",
                     "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "labels: OK" in out and "regenerate: not checked (pendulum/boxddp-T10-v0: its " \
        "recipe names the retired torch Box-DDP" in out and "verify: OK" in out, out
    path = generate_dataset("pendulum/boxddp-T20-v0", tmp_path / "x.h5", progress=False,
                            parameters={**published, "solver": generation.SOLVER},
                            counts={"train": 2, "val": 1, "test": 1})
    new = generate_dataset("pendulum/boxddp-T20-seed1-v0", tmp_path / "s.h5", progress=False,
                           counts={"train": 2, "val": 1, "test": 1})
    for p in (path, new):
        with kd.open_dataset(p) as ds:
            assert ds.metadata["expert"]["parameters"]["solver"] == generation.SOLVER
