"""``verify`` checks what a dataset file claims, on any CPU (SPEC §4 "Versions that verify"):
format and sha256, every label certified at its own stored state under the recorded certificate,
every stored step replayed through the env's dynamics; and a file's recorded recipe regenerates
it (a v0 mpc file with its own, residual-only, certificate).

Every published id is verified: the shipped files as they are, the others fetched from the Hub
on loopback (``tests/hub_server.py``). One id per family runs in ``make test`` (boxddp, the
boxddp and mpc OOD curves, mpc v0, the dense mpc v1); the rest are marked ``slow``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub, point_at

import kcpo_gym.data as kd
from kcpo_gym.data import cli
from kcpo_gym.data.verify import LABEL_RTOL, REPLAY_TOL, verify_file
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, generation, mpc

#: One id per dataset family, verified in ``make test``; the others are ``slow``.
FAST_IDS = ("pendulum/boxddp-T10-v0", "pendulum/oodcurve-T10-v0",
            "pendulum/oodcurve-H40-T10-v0", "pendulum/mpc-H40-T10-v0",
            "differential-drive-v1/mpc-H20-T10-v1")
PUBLISHED = [pytest.param(i, marks=() if i in FAST_IDS else pytest.mark.slow)
             for i in kd.list_datasets() if kd.get_entry(i).published]
V0_ID = "pendulum/mpc-H40-T10-v0"


@pytest.fixture
def hub(monkeypatch, tmp_path):
    """An empty cache; the only remote is the Hub on loopback, at its commit."""
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "empty-cache"))
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}) as server:
        point_at(monkeypatch, server)
        monkeypatch.setenv("KCPO_GYM_REMOTE",
                           f"hf://{DATASET_REPO}@{server.commit('dataset', DATASET_REPO)}")
        yield


def test_every_manifest_id_is_published_and_one_per_family_runs_fast():
    assert len(PUBLISHED) == len(kd.list_datasets()) and set(FAST_IDS) <= set(kd.list_datasets())


@pytest.mark.parametrize("dataset_id", PUBLISHED)
def test_published_dataset_verifies(dataset_id, hub):
    ds = kd.load(dataset_id, progress=False)
    assert ds.source in ("shipped", "remote")
    report = verify_file(ds.path)
    assert report.ok, report.problems
    assert [c.name for c in report.results] == ["format", "sha256", "labels", "replay"]
    assert all(c.status == "ok" for c in report.results), report.checks
    labels, replay = report["labels"].data, report["replay"].data
    claimed = sum(int(ds[s]["converged"].sum()) for s in ds.splits)
    assert labels["labels"] == labels["certified_at_stored_plan"] == claimed > 0
    assert labels["max_cost_gap"] <= LABEL_RTOL
    assert replay["plan_steps"] == sum(ds.counts.values()) * (ds.horizon + 1)
    assert replay["max_plan_error"] <= REPLAY_TOL
    params = ds.metadata["expert"]["parameters"]
    if "/mpc-" in dataset_id and params["keep"] == 1:  # dense, boxes: every step stored
        episodes = params["episodes"]
        assert replay["episode_steps"] == 99 * sum(episodes.values())
        assert replay["max_episode_error"] <= REPLAY_TOL
    else:
        assert replay["episode_steps"] == 0


def test_the_finding_v0_mpc_verifies_through_the_cli(capsys):
    """``kcpo-gym datasets verify pendulum/mpc-H40-T10-v0``: one line per check, exit 0."""
    assert cli.main(["datasets", "verify", V0_ID]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split(": ")[1] for line in lines[:-1]] == ["format", "sha256", "labels",
                                                            "replay"]
    assert "decrease_tol None" in lines[2] and "1800 of 1800" in lines[2]
    assert lines[-1] == "verify: OK"
    assert cli.main(["datasets", "verify", "pendulum/boxddp-T10-v0", "--json"]) == 0
    (report,) = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["dataset_id"] == "pendulum/boxddp-T10-v0"
    assert [(c["name"], c["status"]) for c in report["checks"]] == [
        ("format", "ok"), ("sha256", "ok"), ("labels", "ok"), ("replay", "ok")]
    assert report["checks"][2]["data"]["labels"] == 1400


# -- files that must fail ----------------------------------------------------------------------
def _copy(dataset_id: str, tmp_path, samples: int = 12):
    """The first ``samples`` of every split of a shipped file, as writable arrays, and its
    metadata (the copy is not the published file: verify it with ``checksum=False``)."""
    with kd.load(dataset_id) as ds:
        splits = {s: {k: np.array(v[:samples]) for k, v in ds[s].items()} for s in ds.splits}
        meta = {k: v for k, v in ds.metadata.items() if k not in ("format", "format_version")}
    return splits, meta


def test_a_perturbed_label_fails_certification_and_still_replays(tmp_path, capsys):
    splits, meta = _copy("pendulum/boxddp-T10-v0", tmp_path)
    s = splits["test"]
    expert = BoxDDPExpert(meta["env_id"], horizon=10)
    env_system = expert.system
    u = s["u"].copy()
    u[3, 4] = 0.5 * (u[3, 4] + 0.5 * (s["u_lower"][3] + s["u_upper"][3]))  # halfway to the
    assert abs(u[3, 4, 0] - s["u"][3, 4, 0]) > 0.1  # box's centre: a consistent plan...
    x = [s["x_init"][3:4]]
    for t in range(10):
        x.append(np.asarray(env_system.dynamics(x[-1], u[3:4, t])))
    x = np.concatenate(x)[None]
    s["u"][3], s["x"][3] = u[3], x[0]
    s["cost"][3] = expert.plan_cost(torch.from_numpy(x), torch.from_numpy(u[3:4])).item()
    path = kd.write_dataset(tmp_path / "label.h5", splits, meta)  # ...that is no optimum
    report = verify_file(path, checksum=False)
    assert not report.ok and report["replay"].ok and report["format"].ok
    assert not report["labels"].ok and "test: 1 label(s) fail" in report["labels"].detail
    assert cli.main(["datasets", "verify", str(path)]) == 1
    out = capsys.readouterr().out
    assert "FAILED labels: test: 1 label(s)" in out and out.strip().endswith("verify: FAILED")
    # a label whose cost is not its plan's fails too (the plan itself still certifies)
    splits, meta = _copy("pendulum/boxddp-T10-v0", tmp_path)
    splits["val_ood"]["cost"][5] += 10 * LABEL_RTOL * max(1.0, splits["val_ood"]["cost"][5])
    report = verify_file(kd.write_dataset(tmp_path / "cost.h5", splits, meta), checksum=False)
    assert not report["labels"].ok and "val_ood: 1 label cost(s)" in report["labels"].detail


def test_a_perturbed_stored_state_fails_replay(tmp_path):
    splits, meta = _copy("pendulum/mpc-H40-T10-v0", tmp_path)
    splits["train"]["x"][7, 6, 1] += 1e-6
    report = verify_file(kd.write_dataset(tmp_path / "x.h5", splits, meta), checksum=False)
    assert report["labels"].ok  # labels are re-solved from x_init and u_plan
    assert not report["replay"].ok
    assert "train: 1 plan(s) do not replay (sample 7, step 6" in report["replay"].detail


def test_a_wrong_sha256_fails():
    dataset_id = "pendulum/boxddp-T10-v0"
    manifest = kd.registry.get_manifest()
    wrong = dataclasses.replace(manifest,
                                entries={**manifest.entries, dataset_id: dataclasses.replace(
                                    manifest.get(dataset_id), sha256="0" * 64)})
    path = kd.load(dataset_id).path
    report = verify_file(path, manifest=wrong, labels=False, replay=False)
    assert not report.ok and "does not match the manifest" in report["sha256"].detail
    assert [c.name for c in report.results] == ["format", "sha256"]
    assert verify_file(path, labels=False, replay=False).ok


# -- closed-loop steps, the dense sets ---------------------------------------------------------
SMALL_EPISODES = {"train": 2, "val": 1, "test": 1, "val_ood": 1, "test_ood": 1}


@pytest.fixture
def small_dense(generating_home, monkeypatch):
    """A dense (every step) mpc set of a shrunk protocol: 6 episodes of 4 steps, H=20."""
    monkeypatch.setattr(mpc, "EPISODES", SMALL_EPISODES)
    monkeypatch.setattr(mpc, "STEPS", 4)
    return mpc.generate_mpc_dataset("pendulum/mpc-H20-T10-v1", generating_home / "d.h5",
                                    progress=False)


def test_dense_episodes_replay_and_a_moved_visited_state_fails(small_dense, tmp_path):
    report = verify_file(small_dense)
    assert report.ok, report.problems
    assert report["replay"].data["episode_steps"] == 3 * 6  # steps 0→1→2→3 of 6 episodes
    with kd.open_dataset(small_dense) as ds:
        splits = {s: {k: np.array(v) for k, v in ds[s].items()} for s in ds.splits}
        meta = {k: v for k, v in ds.metadata.items() if k not in ("format", "format_version")}
    s = splits["train"]
    i = int(np.flatnonzero((s["episode"] == 1) & (s["t"] == 2))[0])
    env_system = system("pendulum")
    s["x_init"][i, 0] += 1e-6  # a visited state moved, its plan rolled out again from it
    x = [s["x_init"][i:i + 1]]
    for t in range(10):
        x.append(np.asarray(env_system.dynamics(x[-1], s["u"][i:i + 1, t])))
    s["x"][i] = np.concatenate(x)
    report = verify_file(kd.write_dataset(tmp_path / "moved.h5", splits, meta))
    assert not report["replay"].ok
    assert "train: 2 visited state(s) do not follow from the step before (episode 1, t 1" in \
        report["replay"].detail  # the moved state, and the one it led to


# -- the recorded recipe -----------------------------------------------------------------------
def test_absent_keys_map_to_the_version_that_wrote_the_file():
    entry = kd.get_entry
    v0 = mpc.recipe_from_parameters(entry("cartpole-swingup/mpc-H40-T10-v0").expert["parameters"])
    assert (v0.decrease_tol, v0.retry_continuations, v0.solver) == \
        (None, 0, "kcpo_gym.control.box_ddp")
    assert (v0.keep, v0.steps, v0.episodes["train"]) == (10, 100, 100)
    pend = mpc.recipe_from_parameters(entry(V0_ID).expert["parameters"])
    assert (pend.decrease_tol, pend.retry_continuations) == (None, 3)  # recorded
    dense = mpc.recipe_from_parameters(entry("pendulum/mpc-H40-T10-v1").expert["parameters"])
    assert (dense.decrease_tol, dense.keep) == (1e-7, 1)
    curve = mpc.recipe_from_parameters(
        entry("pendulum/oodcurve-H40-T10-v0").expert["parameters"])
    assert (curve.decrease_tol, curve.retry_continuations) == (1e-7, mpc.RETRY_CONTINUATIONS)
    with pytest.raises(ValueError, match="solver 'other'"):
        mpc.recipe_from_parameters({**entry(V0_ID).expert["parameters"], "solver": "other"})
    # new files record every key; a published id generates from its own recorded recipe
    new = mpc.mpc_parameters("KCPO/Pendulum-v0", 40, 10, 0)
    assert {"decrease_tol", "retry_continuations", "solver"} <= set(new)
    assert generation.published_parameters(V0_ID) == entry(V0_ID).expert["parameters"]
    assert generation.published_parameters("pendulum/mpc-H40-T10-seed1-v0") is None


def test_v0_file_regenerates_with_its_own_certificate(tmp_path, monkeypatch):
    """The published v0 set's test_ood starts (t = 0), planned again by a tiny run of its own
    recipe's certificate under the one solver, give its recorded labels (the recipe as it
    stands names the retired torch solver and is not run again); today's certificate
    (``decrease_tol``) moves one of them (test_ood episode 19, J = 0.0326) by more than the
    label contract."""
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    with kd.load(V0_ID) as ds:
        published = dict(ds.metadata["expert"]["parameters"])
        s = ds["test_ood"]
        first = np.asarray(s["t"]) == 0
        recorded = {k: np.asarray(s[k])[first] for k in ("x_init", "u_plan", "cost")}
    tiny = {"episodes": {"train": 1, "val": 1, "test": 1, "val_ood": 1, "test_ood": 20},
            "steps": 1}
    with pytest.raises(kd.GeneratorUnavailableError, match=f"datasets download {V0_ID}"):
        mpc.generate_mpc_dataset(V0_ID, tmp_path / "v0.h5", progress=False,
                                 parameters={**published, **tiny})
    v0 = mpc.generate_mpc_dataset(V0_ID, tmp_path / "v0.h5", progress=False,
                                  parameters={**published, **tiny,
                                              "solver": generation.SOLVER})
    today = mpc.generate_mpc_dataset(
        V0_ID, tmp_path / "today.h5", progress=False,
        parameters={**mpc.mpc_parameters("KCPO/Pendulum-v0", 40, 10, 0), **tiny})
    with kd.open_dataset(v0) as a, kd.open_dataset(today) as b:
        assert "decrease_tol" not in a.metadata["expert"]["parameters"]
        assert a.metadata["expert"]["parameters"]["episodes"] == tiny["episodes"]
        np.testing.assert_array_equal(a["test_ood"]["x_init"], recorded["x_init"])
        np.testing.assert_allclose(a["test_ood"]["u_plan"], recorded["u_plan"], atol=1e-6)
        np.testing.assert_allclose(a["test_ood"]["cost"], recorded["cost"], rtol=1e-9)
        moved = (recorded["cost"] - b["test_ood"]["cost"]) / np.maximum(1, recorded["cost"])
        assert moved[19] > 10 * LABEL_RTOL and np.abs(recorded["cost"][19] - 0.0326) < 1e-4
        assert b.metadata["expert"]["parameters"]["decrease_tol"] == mpc.DECREASE_TOL


class _Stop(Exception):
    """Raised by a stand-in for the generation's run, with the recipe it was given."""


def test_a_published_id_generates_from_its_manifest_recipe(tmp_path, monkeypatch):
    """Without ``parameters``, a published id's generator runs the recipe its manifest entry
    records (v0: no decrease test, no warm continuations for cartpole) under the one solver
    when it names it (the boxes sets), and refuses it when it names the retired torch solver
    (the v0 and v1 sets: their bits are not made again); an unpublished id runs today's."""
    def stop(*args, recipe=None, **kwargs):
        raise _Stop(recipe)

    monkeypatch.setattr(mpc, "run_mpc_episodes", stop)
    seen = {}
    for dataset_id in (V0_ID, "cartpole-swingup/mpc-H40-T10-v0", "pendulum/mpc-H40-T10-v1"):
        with pytest.raises(kd.GeneratorUnavailableError, match="retired torch Box-DDP"):
            mpc.generate_mpc_dataset(dataset_id, tmp_path / "x.h5", progress=False)
        one = {**generation.published_parameters(dataset_id), "solver": generation.SOLVER}
        with pytest.raises(_Stop) as info:
            mpc.generate_mpc_dataset(dataset_id, tmp_path / "x.h5", progress=False,
                                     parameters=one)
        seen[dataset_id] = info.value.args[0]
    for dataset_id in ("pendulum/mpc-H40-T10-seed1-v0", "pendulum/mpc-H40-T10-boxes-v0"):
        with pytest.raises(_Stop) as info:
            mpc.generate_mpc_dataset(dataset_id, tmp_path / "x.h5", progress=False)
        seen[dataset_id] = info.value.args[0]
    assert seen[V0_ID].decrease_tol is None and seen[V0_ID].retry_continuations == 3
    assert seen["cartpole-swingup/mpc-H40-T10-v0"].retry_continuations == 0
    assert seen["pendulum/mpc-H40-T10-v1"].decrease_tol == 1e-7
    assert seen["pendulum/mpc-H40-T10-boxes-v0"].box_families == mpc.BOX_FAMILIES
    assert seen["pendulum/mpc-H40-T10-seed1-v0"] == dataclasses.replace(
        mpc.current_recipe("pendulum"), steps=system("pendulum").max_episode_steps)
    with pytest.raises(ValueError, match="keep 10"):  # a v0 recipe for the dense id
        mpc.generate_mpc_dataset("pendulum/mpc-H40-T10-v1", tmp_path / "x.h5",
                                 parameters=kd.get_entry(V0_ID).expert["parameters"])
    # the boxddp generator: the given parameters are written back unchanged
    published = kd.get_entry("pendulum/boxddp-T10-v0").expert["parameters"]
    one = {**published, "solver": generation.SOLVER}
    path = generation.generate_dataset("pendulum/boxddp-T10-v0", tmp_path / "b.h5",
                                       counts={"train": 2, "val": 1, "test": 1},
                                       parameters=one, progress=False)
    with kd.open_dataset(path) as ds:
        params = ds.metadata["expert"]["parameters"]
    assert params == {**one, "counts": {"train": 2, "val": 1, "test": 1}}
    assert "decrease_tol" not in params
