"""The docs site (docs/): its code runs as written, its tables are the generated ones, its API
reference lists every public name, and it builds with warnings as errors."""

import importlib
import json
import re
import subprocess
import sys
import zlib

import pytest
from doc_blocks import DOCS, ROOT, docs_pages, run, tags, text

#: package -> its API page. A package with ``__all__`` is documented by exactly those names;
#: ``kcpo_gym.core``, which has none, is its four modules, each by its own ``__all__``.
API_PAGES = {
    "kcpo_gym": "kcpo_gym.md",
    "kcpo_gym.envs": "envs.md",
    "kcpo_gym.control": "control.md",
    "kcpo_gym.experts": "experts.md",
    "kcpo_gym.data": "data.md",
    "kcpo_gym.policies": "policies.md",
    "kcpo_gym.leaderboard": "leaderboard.md",
    "kcpo_gym.core.validation": "core.md",
    "kcpo_gym.core.files": "core.md",
    "kcpo_gym.core.cli": "core.md",
    "kcpo_gym.core.platform": "core.md",
}
AUTO = re.compile(r"^\.\. auto(?:class|function|data|exception|attribute)::\s+(\S+)\s*$", re.M)

#: The docs pages' tested python blocks, by page.
TESTED = {
    "bounds.md": ["bounds"],
    "envs/index.md": ["envs"],
    "solvers.md": ["solvers"],
    "datasets.md": ["datasets"],
    "policies.md": ["policies", "plugin"],
    "leaderboard.md": ["leaderboard"],
}


def public_names(package: str) -> set[str]:
    module = importlib.import_module(package)
    if package == "kcpo_gym":
        assert not hasattr(module, "__all__")  # its face: the subpackages and the version
        return {"__version__"}
    return set(module.__all__)


def documented(page: str, package: str) -> set[str]:
    """The names of ``package`` an autodoc directive of the API page documents."""
    names = set()
    for target in AUTO.findall(text(DOCS / "api" / page)):
        owner, _, name = target.rpartition(".")
        if owner == package:
            names.add(name)
    return names


@pytest.mark.parametrize("package", sorted(API_PAGES))
def test_the_api_reference_lists_every_public_name(package):
    assert documented(API_PAGES[package], package) == public_names(package)


def test_every_python_block_is_tagged_and_tested():
    found = {}
    for page in docs_pages():
        page_tags = tags(page)
        assert None not in page_tags, f"{page}: an untagged python block"
        if page_tags:
            found[page.relative_to(DOCS).as_posix()] = page_tags
    assert found == TESTED
    for page in docs_pages():
        assert "# readme:" not in text(page), page  # the README's blocks stay in the README


def test_bounds_example_constraint_report():
    ns = run(DOCS / "bounds.md", "bounds")
    assert ns["env"].action_space.low[0] == -5
    assert ns["info"]["constraint_violation"].shape == (4096,)
    assert ns["obs"]["u_lower"].shape == (4096, 1) and (ns["obs"]["u_lower"] == -1).all()
    single = run(DOCS / "bounds.md", "bounds", upto="vec = ")
    assert single["info"]["constraint_violation"] == 1.0 and single["info"]["violating_steps"] == 1


def test_envs_example_runs():
    ns = run(DOCS / "envs" / "index.md", "envs")
    assert ns["x"].shape == (1000, 5) and ns["x_next"].shape == (1000, 5)
    assert ns["cost"].shape == (1000,)


def test_solvers_example_runs():
    ns = run(DOCS / "solvers.md", "solvers")
    sol = ns["sol"]
    assert sol.u.shape == (100, 20, 2) and sol.x.shape == (100, 21, 8)
    assert bool(sol.converged.all()) and sol.u.abs().max() <= 1.0
    assert float(sol.kkt_residual.max()) <= 1e-9
    assert ns["x0"].grad is not None and ns["x0"].grad.shape == (100, 8)


def test_datasets_example_runs_offline(monkeypatch, tmp_path):
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    ns = run(DOCS / "datasets.md", "datasets")
    ds = ns["ds"]
    assert ds.source == "shipped"
    assert ds["train"]["u"].shape == (1000, 10, 1) and ds["test_ood"]["x"].shape == (100, 11, 5)
    assert ds.summary()["test_ood"]["converged_fraction"] == 1.0
    assert not ds["train"]["u"].flags.writeable


def test_policies_example_runs(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    ns = run(DOCS / "policies.md", "policies")
    u, lo, hi = ns["u"], ns["lo"], ns["hi"]
    assert tuple(u.shape) == (2, 10, 1)
    assert bool(((u >= lo[:, None]) & (u <= hi[:, None])).all())
    assert ns["info"]["constraint_violation"] == 0.0
    assert sorted(ns["history"][-1]) == ["epoch", "seconds", "train_loss", "val_mse",
                                         "val_ood_mse"]
    assert (tmp_path / "kcpo_pendulum.safetensors").is_file()
    torch = ns["torch"]
    assert torch.equal(ns["q"].plan(ns["x"], lo, hi), ns["p"].plan(ns["x"], lo, hi))
    assert ns["pretrained"].name == "kcpo" and ns["pretrained"].horizon == 10
    assert {"kcpo", "reflexnet", "riccatinet", "rnn"} <= set(ns["policies"].list_policies())


def test_plugin_example_trains_and_plans_inside_the_box():
    ns = run(DOCS / "policies.md", "plugin")
    u = ns["u"]
    assert tuple(u.shape) == (2, 10, 1) and len(ns["history"]) == 1
    lo, hi = ns["torch"].tensor([[-0.5], [-2.0]]), ns["torch"].tensor([[0.5], [1.0]])
    assert bool(((u >= lo[:, None]) & (u <= hi[:, None])).all())
    assert ns["p"].name == "linear" and ns["LinearPolicy"].__bases__ == (ns["Policy"],)


def test_leaderboard_example_shows_the_committed_results(monkeypatch):
    monkeypatch.chdir(ROOT)
    ns = run(DOCS / "leaderboard.md", "leaderboard")
    table = ns["table"]
    for env in ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                "KCPO/DifferentialDrive-v0"):
        assert env in table
    assert (ROOT / "leaderboards" / "paper-T10" / "leaderboard.md").read_text().strip() \
        == table.strip()


def test_paper_table_is_the_committed_leaderboard():
    """The paper-preset table is generated from leaderboards/paper-T10, not typed."""
    from kcpo_gym.leaderboard.report import comparison_table

    board = json.loads((ROOT / "leaderboards" / "paper-T10" / "leaderboard.json").read_text())
    assert board["protocol"]["epochs"] == 250 and len(board["protocol"]["seeds"]) == 10
    assert comparison_table(board) in text(DOCS / "results.md")


def test_mpc_table_is_the_committed_leaderboard():
    """The mpc-preset table is generated from leaderboards/mpc-T10 (closed-loop columns and the
    data's expert), not typed, and that board is the mpc family's full protocol."""
    from kcpo_gym.leaderboard import FAMILY_ENVS, PRESETS
    from kcpo_gym.leaderboard.report import closed_loop_table

    board = json.loads((ROOT / "leaderboards" / "mpc-T10" / "leaderboard.json").read_text())
    protocol = board["protocol"]
    assert protocol["data"] == "mpc" and protocol["epochs"] == PRESETS["mpc"]["epochs"]
    assert list(protocol["seeds"]) == list(PRESETS["mpc"]["seeds"])
    assert sorted({r["env_id"] for r in board["rows"]}) == sorted(FAMILY_ENVS["mpc"])
    assert len(board["experts"]) == len(FAMILY_ENVS["mpc"])
    assert closed_loop_table(board) in text(DOCS / "results.md")


def test_mpc_dataset_table_is_the_recorded_benchmark():
    """The receding-horizon dataset table comes from benchmarks/results/datasets_mpc.json (the
    measured MPC success, steps to goal, binding shares and generation times), and its ids are
    the published ones."""
    from kcpo_gym.experts.mpc import mpc_dataset_ids

    rows = json.loads((ROOT / "benchmarks" / "results" / "datasets_mpc.json").read_text())["rows"]
    assert [r["dataset"] for r in rows] == mpc_dataset_ids()
    page = text(DOCS / "datasets.md")
    for r in rows:
        a, b = r["mpc"]["in_dist"], r["mpc"]["ood"]
        assert a["success"] >= 0.95, r["dataset"]
        line = (f"| `{r['dataset']}` | {r['H']} | {a['success']:.0%} / {b['success']:.0%} | "
                f"{a['median_steps_to_goal']:g} / {b['median_steps_to_goal']:g} | "
                f"{a['at_bound_first20']:.0%} / {b['at_bound_first20']:.0%} | "
                f"{r['seconds']:.0f} s |")
        assert line in page, line


def test_zoo_table_is_the_zoo_manifest():
    """The zoo table (test / test_ood MSE, the paper's in brackets, bold: the lowest OOD MSE per
    env) is zoo/manifest.json's metrics and report.PAPER_REFERENCE, printed by one rule: below
    0.01 in e-notation with three digits, else three significant digits."""
    from kcpo_gym.leaderboard.report import PAPER_REFERENCE

    def number(x: float) -> str:
        return f"{x:.2e}" if abs(x) < 0.01 else f"{x:.3g}"

    paper = {(r["env_id"], r["policy"]): r for r in PAPER_REFERENCE}
    by_env: dict = {}
    for entry in json.loads((ROOT / "zoo" / "manifest.json").read_text())["policies"].values():
        short = entry["dataset_id"].split("/")[0]
        by_env.setdefault((short, entry["env_id"]), {})[entry["policy"]] = entry["metrics"]
    assert len(by_env) == 4
    page = text(DOCS / "policies.md")
    for (short, env_id), metrics in by_env.items():
        best = min(metrics, key=lambda p: metrics[p]["mse_test_ood"])
        cells = []
        for policy in ("kcpo", "rnn", "reflexnet", "riccatinet"):
            m, ref = metrics[policy], paper[(env_id, policy)]
            ood = number(m["mse_test_ood"])
            cells.append(f"{number(m['mse_test'])} / {f'**{ood}**' if policy == best else ood} "
                         f"({number(ref['mse_test'])} / {number(ref['mse_test_ood'])})")
        line = f"| {short} | " + " | ".join(cells) + " |"
        assert line in page, line


def test_statistics_page_names_the_bootstrap_constants():
    from kcpo_gym.leaderboard import statistics

    page = text(DOCS / "leaderboard.md")
    assert f"{statistics.RESAMPLES} seeded resamples" in page
    lo, hi = (1 - statistics.CONFIDENCE) / 2, (1 + statistics.CONFIDENCE) / 2
    assert f"their {lo:.1%} and {hi:.1%}" in page


def test_benchmarks_page_includes_every_recorded_result():
    page = text(DOCS / "benchmarks.md")
    for result in sorted((ROOT / "benchmarks" / "results").glob("*.md")):
        assert f"```{{include}} ../benchmarks/results/{result.name}\n" in page, result.name


def _inventory(path) -> set[str]:
    """The object names of a Sphinx objects.inv (version 2: four header lines, then zlib)."""
    data = path.read_bytes()
    body = zlib.decompress(data.split(b"\n", 4)[4]).decode()
    return {line.split(" ", 1)[0] for line in body.splitlines() if line}


def test_the_site_builds_without_a_warning(tmp_path):
    """``sphinx-build -W`` (as ``make docs``): every page, every autodoc target imported and
    rendered; the inventory holds every public name of every package."""
    out = tmp_path / "html"
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-E", "-b", "html",
         "-d", str(tmp_path / "doctrees"), str(DOCS), str(out)],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "WARNING" not in proc.stderr and "ERROR" not in proc.stderr, proc.stderr[-4000:]
    objects = _inventory(out / "objects.inv")
    for package in API_PAGES:
        for name in public_names(package):
            assert f"{package}.{name}" in objects, f"{package}.{name}"
    for page in docs_pages():
        html = out / page.relative_to(DOCS).with_suffix(".html")
        assert html.is_file(), html


def test_budget_tables_are_the_committed_sub_boards():
    """The data-budget tables (in-dist and OOD) are generated from leaderboards/mpc-T10-v1 and
    its budget/K<k>/ sub-boards (whatever runs they hold so far), not typed."""
    from kcpo_gym.leaderboard.report import budget_table

    board = ROOT / "leaderboards" / "mpc-T10-v1"
    page = text(DOCS / "results.md")
    for box in ("test", "test_ood"):
        assert budget_table(board, box) in page, box


def test_traced_claims_name_their_script(monkeypatch):
    """Each traced claim on the results page names benchmarks/traced.py and a subcommand the
    script has; a claim said to be run has its record, and prints the recorded numbers
    (benchmarks/results/traced_<claim>.json); the others say they are not yet run."""
    import importlib.util

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("traced", ROOT / "benchmarks" / "traced.py")
    traced = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(traced)
    section = text(DOCS / "results.md").split("### Traced claims")[1].split("\n### ")[0]
    assert "`benchmarks/traced.py`" in section and "`benchmarks/results/traced.md`" in section
    named = re.findall(r"^- `([a-z-]+)` \(", section, flags=re.M)
    assert sorted(named) == sorted(traced.CLAIMS)
    bullets = {name: " ".join(part.split()) for name, part in zip(
        named, re.split(r"^- `[a-z-]+` ", section, flags=re.M)[1:])}
    for name in named:
        recorded = ROOT / "benchmarks" / "results" / f"traced_{name.replace('-', '_')}.json"
        assert recorded.is_file() == ("run once" in bullets[name]), name
        assert recorded.is_file() != ("not yet run" in bullets[name]), name
    result = json.loads((ROOT / "benchmarks" / "results" / "traced_pendulum_ood.json")
                        .read_text())
    rows = {r["policy"]: r for r in result["rows"]}
    assert result["epochs"] == "the preset's" and result["seed"] == 0
    words = bullets["pendulum-ood"]

    def pct(x: float) -> str:
        return f"{100 * x:.1f}".rstrip("0").rstrip(".") + "%"

    expected = [
        f"{pct(rows['reflexnet']['at_bound_first10'])} of its first 10 steps",
        f"the MPC's are in {pct(rows['mpc']['at_bound_first10'])}",
        f"KCPO's in {pct(rows['kcpo']['at_bound_first10'])}",
        f"|E| {rows['reflexnet']['median_closest_abs_energy']:.3g}",
        f"KCPO {rows['kcpo']['median_closest_abs_energy']:.2g}",
        f"the MPC {rows['mpc']['median_closest_abs_energy']:.2f}",
        f"{rows['reflexnet']['end_swinging']} of its {rows['reflexnet']['episodes']} episodes",
        f"({rows['reflexnet']['failed']} fail)",
        f"catch it in {rows['kcpo']['failed']} of {rows['kcpo']['episodes']}",
        f"ReflexNet succeeds in {pct(rows['reflexnet']['success'])}, as the board's seed 0 "
        f"does" if rows["reflexnet"]["success"] == rows["reflexnet"]["committed_success_ood"]
        else "no such sentence",
        f"KCPO in {pct(rows['kcpo']['success'])}, the board's in "
        f"{pct(rows['kcpo']['committed_success_ood'])}"]
    for fragment in expected:
        assert fragment in words, fragment
