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
#: ``kcpo_gym.core``, which has none, is its five modules, each by its own ``__all__``.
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
    "kcpo_gym.core.published": "core.md",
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

    def pct_range(values: list[float]) -> str:
        def one(x: float) -> str:
            return f"{100 * x:.0f}" if 100 * x >= 10 else f"{100 * x:.1f}"

        return f"{one(min(values))}–{one(max(values))}%"

    goal = json.loads((ROOT / "benchmarks" / "results" / "traced_near_goal.json").read_text())
    g = {r["policy"]: r for r in goal["rows"]}
    states = goal["states"]
    words = bullets["near-goal"]
    for fragment in (f"({states['free']:,} of the 2,000 test states",
                     f"by a median {pct_range([r['median_rel_error_free'] for r in g.values()])}",
                     f"({states['binding']} states, a median "
                     f"{states['median_distance_binding']:.1f} m away) by "
                     f"{pct_range([r['median_rel_error_binding'] for r in g.values()])}",
                     f"KCPO {g['kcpo']['median_final_distance_m']:.2f}",
                     f"the RNN {g['rnn']['median_final_distance_m']:.2f}",
                     f"succeed in {pct_range([r['success'] for r in g.values()])}"):
        assert fragment in words, fragment
    assert max(r["median_final_control_of_half_width"] for r in g.values()) <= 1e-5
    top = json.loads((ROOT / "benchmarks" / "results" / "traced_near_top.json").read_text())
    ric = [r for r in top["rows"] if r["policy"] == "riccatinet"]
    ref = {r["seed"]: r for r in top["rows"] if r["policy"] == "reflexnet"}
    ratios = [r["first_control_mse_near_top"] / ref[r["seed"]]["first_control_mse_near_top"]
              for r in ric]
    words = bullets["near-top"]
    for fragment in (f"in {pct_range([r['reach_top'] for r in ric])} of the episodes but "
                     f"succeeds in {pct_range([r['success'] for r in ric])}",
                     f"{min(ratios):.1f}–{max(ratios):.1f}×",
                     f"on the {top['states_near_top']:,} test states"):
        assert fragment in words, fragment


# -- the published boards' plain words ------------------------------------------------------------
#: A number in the plain words: "−60", "0.0137", "61,990", "2.4e-3" (a range "139–153" is two).
NUMBER = re.compile(r"(?<![\w.])[−-]?\d[\d,]*(?:\.\d+)?(?:e[−-]?\d+)?")

#: Per section, the numbers of its plain words that are not values of the board, and why.
NOT_ON_THE_BOARD = {
    "paper-T10": {
        "4": "the ratio 0.0544 / 0.0137", "2.5": "the ratio 2.80 / 1.10",
        "3.1": "the paper's ratio 0.046 / 0.0147", "2.1": "the paper's ratio 2.77 / 1.31",
        "100": "the protocol's steps, the score's 100 mark, the controls' ±100",
        "10": "T=10, the seeds", "0": "the score's zero",
        "1": "the T=10 expert's swing-up success (references)",
        "61,990": "the old zero, random wheel speeds (references)",
        "94.5": "the old zero's score of doing nothing (before the rescore)",
        "43": "the old zero's scores (before the rescore)",
        "99": "the old zero's scores (before the rescore)",
        "0.58": "a train loss (the runs' curves)",
    },
    "mpc-T10": {
        "10": "T=10", "100": "the score's mark, the episodes", "70": "the target",
        "3": "of the 4 envs", "4": "of the 4 envs",
        "15.7": "the MPC's time at the references' publication",
        "19.7": "the MPC's time at the references' publication",
        "27.5": "the MPC's time at the references' publication",
        "52.5": "the MPC's time at the references' publication",
        "20": "the ratio 0.70 / 15.7", "40": "the ratio 0.73 / 27.5",
        "47": "learning_curves_mpc.md", "3.4": "learning_curves_mpc.md",
        "1000": "the dataset's train samples",
    },
}


def _board_values(name: str) -> set[float]:
    """Every number a board holds: per row and metric its mean, std, median, ci95 and stratified
    interval, the data's expert's numbers, every run's metrics (success also in percent)."""
    import math

    board_dir = ROOT / "leaderboards" / name
    board = json.loads((board_dir / "leaderboard.json").read_text())
    out: set[float] = set()

    def add(v, percent: bool) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out.update({float(v), 100.0 * v} if percent else {float(v)})

    for row in board["rows"]:
        for metric, s in row["metrics"].items():
            percent = "success" in metric
            for key in ("mean", "std", "median"):
                add(s.get(key), percent)
            for v in [*(s.get("ci95") or []), *((s.get("interval") or {}).get("ci95") or [])]:
                add(v, percent)
    for e in board.get("experts", []):
        for key, v in e.items():
            add(v, "success" in key)
    for path in sorted((board_dir / "runs").glob("*.json")):
        for metric, v in json.loads(path.read_text())["metrics"].items():
            add(v, "success" in metric)
    return out


def _plain_words(section: str) -> str:
    """The plain words under a board's section of the results page."""
    page = text(DOCS / "results.md")
    if section == "paper-T10":
        body = page.split("## The paper preset")[1].split("## The mpc preset")[0]
    else:
        body = page.split("## The mpc preset")[1].split("<!-- dense-board: start -->")[0]
    return "In plain words" + body.split("In plain words", 1)[1]


def _matches(token: str, values: set[float]) -> bool:
    """Whether a board value prints as ``token`` (to its last printed digit)."""
    t = token.replace("−", "-").replace(",", "")
    mantissa, _, exponent = t.partition("e")
    digits = len(mantissa.split(".")[1]) if "." in mantissa else 0
    half = 0.5 * 10.0 ** ((int(exponent) if exponent else 0) - digits)
    return any(abs(v - float(t)) <= half * (1 + 1e-9) for v in values)


@pytest.mark.parametrize("section", sorted(NOT_ON_THE_BOARD))
def test_every_number_of_the_plain_words_is_on_the_board(section):
    """Each number of a published board's plain words is a value of that board (the mpc
    section also cites the paper board) printed to its digits, or is listed, with why, in
    NOT_ON_THE_BOARD; and nothing listed there is stale."""
    values = _board_values(section)
    if section == "mpc-T10":
        values |= _board_values("paper-T10")
    allowed = NOT_ON_THE_BOARD[section]
    words = _plain_words(section)
    tokens = [m.group(0).rstrip(",") for m in NUMBER.finditer(words)]
    missing = [t for t in tokens if t not in allowed and not _matches(t, values)]
    assert missing == []
    assert set(allowed) <= set(tokens)


#: The plain words' marks: (board, env, metric, the marks the words state, a fragment of them).
STATED_MARKS = [
    ("paper-T10", "KCPO/Pendulum-v0", "mse_test_ood", {"kcpo": "best"}, "pendulum: 0.0137"),
    ("paper-T10", "KCPO/CartpoleSwingUp-v0", "mse_test_ood", {"kcpo": "best"},
     "cart-pole: 1.10"),
    ("paper-T10", "KCPO/Reacher-v0", "mse_test_ood", {"kcpo": "best"}, "reacher: 0.0059"),
    ("paper-T10", "KCPO/Pendulum-v0", "mse_test", {"kcpo": "tie", "reflexnet": "tie"},
     "tied with ReflexNet on pendulum"),
    ("paper-T10", "KCPO/CartpoleSwingUp-v0", "mse_test", {"kcpo": "tie", "rnn": "tie"},
     "the RNN on cart-pole"),
    ("paper-T10", "KCPO/Reacher-v0", "mse_test",
     {"kcpo": "tie", "rnn": "tie", "reflexnet": "tie"}, "all three tied"),
    ("paper-T10", "KCPO/DifferentialDrive-v0", "mse_test_ood",
     {p: "tie" for p in ("kcpo", "reflexnet", "riccatinet", "rnn")}, "139–153, all four tied"),
    ("paper-T10", "KCPO/CartpoleSwingUp-v0", "closed_loop_score_test", {"rnn": "best"},
     "bold in-dist and OOD"),
    ("paper-T10", "KCPO/CartpoleSwingUp-v0", "closed_loop_score_ood", {"rnn": "best"},
     "bold in-dist and OOD"),
    ("paper-T10", "KCPO/Pendulum-v0", "closed_loop_score_ood",
     {"kcpo": "tie", "riccatinet": "tie"}, "tied with RiccatiNet's 7 [−8, 22]"),
    ("paper-T10", "KCPO/Pendulum-v0", "success_ood", {"kcpo": "tie", "riccatinet": "tie"},
     "the same tie"),
    ("paper-T10", "KCPO/Pendulum-v0", "closed_loop_score_test",
     {p: "tie" for p in ("kcpo", "reflexnet", "riccatinet", "rnn")}, "every policy ties"),
    ("paper-T10", "KCPO/Reacher-v0", "closed_loop_score_test",
     {"kcpo": "tie", "reflexnet": "tie"}, "tied with ReflexNet's 98.3"),
    ("paper-T10", "KCPO/Reacher-v0", "closed_loop_score_ood", {"kcpo": "best"}, "98.5, bold"),
    ("paper-T10", "KCPO/DifferentialDrive-v0", "closed_loop_score_ood",
     {"rnn": "tie", "riccatinet": "tie"}, "tied with RiccatiNet's wide interval"),
    ("mpc-T10", "KCPO/Pendulum-v0", "closed_loop_score_test", {"reflexnet": "best"},
     "(ReflexNet, bold, 100% success"),
    ("mpc-T10", "KCPO/Reacher-v0", "closed_loop_score_test", {"reflexnet": "best"},
     "(ReflexNet, bold; all four"),
    ("mpc-T10", "KCPO/DifferentialDrive-v1", "closed_loop_score_test",
     {"reflexnet": "tie", "rnn": "tie"}, "tied with the RNN's 83.9"),
    ("mpc-T10", "KCPO/CartpoleSwingUp-v0", "closed_loop_score_test",
     {p: "tie" for p in ("kcpo", "reflexnet", "riccatinet", "rnn")}, "all four tied"),
    ("mpc-T10", "KCPO/Pendulum-v0", "success_ood", {"kcpo": "best"},
     "bold on pendulum by success"),
    ("mpc-T10", "KCPO/Reacher-v0", "success_ood", {"kcpo": "best"},
     "on reacher by success and score"),
    ("mpc-T10", "KCPO/Reacher-v0", "closed_loop_score_ood", {"kcpo": "best"},
     "on reacher by success and score"),
    ("mpc-T10", "KCPO/CartpoleSwingUp-v0", "closed_loop_score_ood",
     {p: "tie" for p in ("kcpo", "reflexnet", "riccatinet", "rnn")}, "the policies tie"),
    ("mpc-T10", "KCPO/DifferentialDrive-v1", "closed_loop_score_ood",
     {"kcpo": "tie", "riccatinet": "tie", "rnn": "tie"}, "the policies tie"),
    ("mpc-T10", "KCPO/DifferentialDrive-v1", "success_ood",
     {"reflexnet": "tie", "riccatinet": "tie", "rnn": "tie"}, "by success ReflexNet's 41%"),
    *[("mpc-T10", env, "step_ms", {"reflexnet": "best"}, "(bold on every env)")
      for env in ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                  "KCPO/DifferentialDrive-v1")],
]


@pytest.mark.parametrize("board, env_id, metric, marks, fragment", STATED_MARKS,
                         ids=[f"{b}-{e.split('/')[1]}-{m}" for b, e, m, _, _ in STATED_MARKS])
def test_the_plain_words_state_the_boards_marks(board, env_id, metric, marks, fragment):
    """Every bold and tie the plain words state is the one report.column_marks gives that
    column (the table's), on the policies named, and no other policy is marked."""
    from kcpo_gym.leaderboard.report import column_marks

    data = json.loads((ROOT / "leaderboards" / board / "leaderboard.json").read_text())
    rows = [r for r in data["rows"] if r["env_id"] == env_id]
    found = {r["policy"]: m for r, m in zip(rows, column_marks(rows, metric)) if m}
    assert found == marks
    assert fragment in " ".join(_plain_words(board).split())


def test_budget_words_are_generated_from_the_sub_boards():
    """The data budget's plain words on the results page are report.budget_paragraph of the
    committed dense board and its sub-boards, byte for byte (every range over every policy)."""
    from doc_blocks import between

    from kcpo_gym.leaderboard.report import budget_paragraph

    words = between(DOCS / "results.md", "<!-- budget-words: start -->",
                    "<!-- budget-words: end -->")
    assert words == "\n" + budget_paragraph(ROOT / "leaderboards" / "mpc-T10-v1")
