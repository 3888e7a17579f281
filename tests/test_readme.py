"""The README, the front page: its code runs as written and says what it claims, its table is
generated, its links lead into the repository (blocks found by their tag, see doc_blocks)."""

import json
import re

from doc_blocks import DOCS, README, ROOT, between, docs_pages, run, tags, text

#: The README's marker lines: the region the docs' quickstart includes, and the dense board's
#: section (header line, table, paragraph) that the docs' results page includes.
QUICKSTART = ("<!-- quickstart: start -->", "<!-- quickstart: end -->")
DENSE_BOARD = ("<!-- dense-board: start -->", "<!-- dense-board: end -->")


def test_every_python_block_is_tagged_and_tested():
    assert tags(README) == ["usage"]


def test_the_front_page_is_short():
    assert len(text(README).splitlines()) <= 200


def test_usage_example_runs_and_matches_its_comments():
    ns = run(README, "usage")
    assert ns["env"].action_space.low[0] == -2  # the default space; the episode's box is (-1, 1)
    assert float(ns["obs"]["u_lower"][0]) == -1 and float(ns["obs"]["u_upper"][0]) == 1
    assert ns["info"]["violating_steps"] == 0 and ns["info"]["constraint_violation"] == 0.0
    assert ns["truncated"] and not ns["terminated"]
    cos_th, sin_th, thdot = ns["env"].unwrapped.state  # "≈ (1, 0, 0): upright at rest"
    assert cos_th > 0.99 and abs(sin_th) < 0.1 and abs(thdot) < 0.1
    assert ns["policy"].name == "kcpo"


def test_the_docs_include_the_readme_regions():
    """The quickstart page and the results page include the README's regions, so the usage block
    and the dense board have one source."""
    quick = between(README, *QUICKSTART)
    assert "# readme: usage" in quick and "](" not in quick  # links would resolve elsewhere there
    dense = between(README, *DENSE_BOARD)
    assert dense.lstrip().startswith("## The dense board") and "](" not in dense
    for page, (start, end) in (("quickstart.md", QUICKSTART), ("results.md", DENSE_BOARD)):
        body = text(DOCS / page)
        assert f":start-after: {start}\n:end-before: {end}\n" in body, page


def test_dense_table_is_the_committed_leaderboard():
    """The README's headline table is the dense board's, generated from
    leaderboards/mpc-T10-v1 (whatever runs it holds: the board runs across sessions), not typed,
    on the mpc-dense protocol."""
    from kcpo_gym.leaderboard import PRESETS
    from kcpo_gym.leaderboard.report import closed_loop_table

    board = json.loads((ROOT / "leaderboards" / "mpc-T10-v1" / "leaderboard.json").read_text())
    protocol, preset = board["protocol"], PRESETS["mpc-dense"]
    assert protocol["data"] == "mpc-dense" and protocol["epochs"] == preset["epochs"]
    assert protocol["batch_size"] == preset["batch_size"]
    assert list(protocol["seeds"]) == list(preset["seeds"])
    assert closed_loop_table(board) in between(README, *DENSE_BOARD)


def test_generated_tables_are_filled():
    """No placeholder of a generated table is left on any page."""
    for page in [README, *docs_pages()]:
        for marker in ("zoo-table", "paper-table", "bench-table", "dense-table", "mpc-table"):
            assert f"<!-- {marker} -->" not in text(page), (page, marker)


def test_readme_cites_nothing_outside_the_repository():
    for page in [README, ROOT / "ARCHITECTURE.md", *docs_pages()]:
        body = text(page)
        assert "SPEC" not in body and "../shared" not in body, page


def test_readme_links_lead_to_files_in_the_repository():
    """The README's relative links (into docs/, to CHANGELOG.md and ARCHITECTURE.md) exist, so
    they work on GitHub; the site's own build checks the links between its pages."""
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text(README))
    assert any(link.startswith("docs/") for link in links)
    for link in links:
        assert "://" not in link, link
        assert (ROOT / link).is_file(), link
    assert "make docs" in text(README) and "docs/_build/html" in text(README)


def test_readme_says_what_the_extras_bring():
    import configparser

    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    extras = set(cfg["options.extras_require"])
    body = text(README)
    for extra in extras - {"bench"}:
        assert f"| `[{extra}]` |" in body, extra


#: The README's generated plain words on the dense board (inside its section).
DENSE_WORDS = ("<!-- dense-words: start -->", "<!-- dense-words: end -->")
DENSE = ROOT / "leaderboards" / "mpc-T10-v1"


def test_dense_board_words_are_generated_from_the_board():
    """Every number and every tie of the README's plain words on the dense board is
    report.dense_board_words of the committed board, byte for byte (regenerate after a board
    changes: replace the text between the dense-words markers with it)."""
    from kcpo_gym.leaderboard.report import dense_board_words

    words = between(README, *DENSE_WORDS)
    assert DENSE_WORDS[0] in between(README, *DENSE_BOARD)
    assert words == "\n" + dense_board_words(DENSE)


def test_the_words_name_every_tie_the_table_marks():
    """Per env and column the words name, as "a tie of", exactly the policies the table marks
    ≈, and as bold the one it prints bold: read back from the README's own table."""
    from kcpo_gym.leaderboard.report import ENV_NAMES, POLICY_NAMES

    section = between(README, *DENSE_BOARD)
    columns = {"success in-dist": "In-dist success", "success OOD": "Success under the OOD box",
               "rel. cost OOD (median)": "Median relative cost under the OOD box"}
    head = next(line for line in section.splitlines() if line.startswith("| env |"))
    names = [c.strip() for c in head.strip("|").split("|")]
    words = " ".join(between(README, *DENSE_WORDS).split())
    checked = 0
    for column, title in columns.items():
        k = names.index(column)
        bullet = words.split(f"**{title}")[1].split("- **")[0]
        for env_id, env in ENV_NAMES.items():
            rows = [[c.strip() for c in line.strip("|").split("|")]
                    for line in section.splitlines()
                    if line.startswith(f"| {env_id} |") and "*the data's" not in line]
            if not rows:
                continue
            clause = bullet.split(f" {env}: ")[1].split("; ")[0]
            tied = sorted(POLICY_NAMES[r[1]] for r in rows if r[k].endswith("≈"))
            bold = [POLICY_NAMES[r[1]] for r in rows if r[k].startswith("**")]
            if tied:
                assert clause.startswith("a tie of"), (column, env, clause)
                named = sorted(p for p in POLICY_NAMES.values() if f"{p} " in clause)
                assert named == tied, (column, env, clause, tied)
            else:
                assert len(bold) == 1 and clause.startswith(bold[0]) and "bold" in clause, (
                    column, env, clause)
            checked += 1
    assert checked == 12


def test_the_budget_ranges_cover_every_policy():
    """The words' in-dist success range per env and K is the lowest to the highest of every
    policy's success on that budget, the RNN's included (recomputed here from the sub-boards)."""
    from kcpo_gym.leaderboard.report import ENV_NAMES, budget_summary
    from kcpo_gym.leaderboard.statistics import record_values

    def pct(x: float) -> str:
        return f"{100 * x:.1f}".rstrip("0").rstrip(".")

    words = " ".join(between(README, *DENSE_WORDS).split()).split("**The data budget**")[1]
    entries = budget_summary(DENSE, "test")
    policies = {e["policy"] for e in entries}
    assert "rnn" in policies and len(policies) == 4
    for env_id in {e["env_id"] for e in entries}:
        for budget in {e["budget"] for e in entries}:
            values = [record_values(e["success"])[0] for e in entries
                      if (e["env_id"], e["budget"]) == (env_id, budget)]
            assert len(values) == len(policies)
            lo, hi = pct(min(values)), pct(max(values))
            span = f"{lo}%" if lo == hi else f"{lo}–{hi}%"
            where = "with all" if budget == "all" else f"at K = {budget[1:]}"
            segment = words.split(f" {ENV_NAMES[env_id]} ", 1)[1].split(";")[0]
            assert f"{span} {where}" in segment, (env_id, budget, span, segment)
