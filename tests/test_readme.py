"""The README, the front page: its code runs as written and says what it claims, its headline (the
box board) and the results page's dense board are generated, its links lead into the repository
(blocks found by their tag, see doc_blocks)."""

import json
import re

from doc_blocks import DOCS, README, ROOT, between, docs_pages, run, tags, text

#: The README's marker lines: the region the docs' quickstart includes, and the box board's
#: section (heading, legend, table, words) that the docs' results page includes.
QUICKSTART = ("<!-- quickstart: start -->", "<!-- quickstart: end -->")
BOX_BOARD = ("<!-- box-board: start -->", "<!-- box-board: end -->")
#: The dense board's section on the results page (heading, table, words).
RESULTS = DOCS / "results.md"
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
    and the box board have one source."""
    quick = between(README, *QUICKSTART)
    assert "# readme: usage" in quick and "](" not in quick  # links would resolve elsewhere there
    box = between(README, *BOX_BOARD)
    assert box.lstrip().startswith("## The box board") and "](" not in box
    for page, (start, end) in (("quickstart.md", QUICKSTART), ("results.md", BOX_BOARD)):
        body = text(DOCS / page)
        assert f":start-after: {start}\n:end-before: {end}\n" in body, page
    assert between(RESULTS, *DENSE_BOARD).lstrip().startswith("## The dense board")


def test_dense_table_is_the_committed_leaderboard():
    """The results page's dense table is generated from leaderboards/mpc-T10-v1 (whatever runs
    it holds: the board runs across sessions), not typed,
    on the mpc-dense protocol."""
    from kcpo_gym.leaderboard import PRESETS
    from kcpo_gym.leaderboard.report import closed_loop_table

    board = json.loads((ROOT / "leaderboards" / "mpc-T10-v1" / "leaderboard.json").read_text())
    protocol, preset = board["protocol"], PRESETS["mpc-dense"]
    assert protocol["data"] == "mpc-dense" and protocol["epochs"] == preset["epochs"]
    assert protocol["batch_size"] == preset["batch_size"]
    assert list(protocol["seeds"]) == list(preset["seeds"])
    assert closed_loop_table(board) in between(RESULTS, *DENSE_BOARD)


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


#: The results page's generated plain words on the dense board (inside its section).
DENSE_WORDS = ("<!-- dense-words: start -->", "<!-- dense-words: end -->")
DENSE = ROOT / "leaderboards" / "mpc-T10-v1"


def test_dense_board_words_are_generated_from_the_board():
    """Every number and every tie of the results page's plain words on the dense board is
    report.dense_board_words of the committed board, byte for byte (regenerate after a board
    changes: replace the text between the dense-words markers with it)."""
    from kcpo_gym.leaderboard.report import dense_board_words

    words = between(RESULTS, *DENSE_WORDS)
    assert DENSE_WORDS[0] in between(RESULTS, *DENSE_BOARD)
    assert words == "\n" + dense_board_words(DENSE)


def test_the_words_name_every_tie_the_table_marks():
    """Per env and column the words name, as "a tie of", exactly the policies the table marks
    ≈, and as bold the one it prints bold: read back from the page's own table."""
    from kcpo_gym.leaderboard.report import ENV_NAMES, POLICY_NAMES

    section = between(RESULTS, *DENSE_BOARD)
    columns = {"success in-dist": "In-dist success", "success OOD": "Success under the OOD box",
               "rel. cost OOD (median)": "Median relative cost under the OOD box"}
    head = next(line for line in section.splitlines() if line.startswith("| env |"))
    names = [c.strip() for c in head.strip("|").split("|")]
    words = " ".join(between(RESULTS, *DENSE_WORDS).split())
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

    words = " ".join(between(RESULTS, *DENSE_WORDS).split()).split("**The data budget**")[1]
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


BOXES = ROOT / "leaderboards" / "mpc-boxes-T10-v0"


def test_the_headline_is_the_box_board_generated_from_it():
    """The README's headline section is report.box_board_section of the committed box board,
    byte for byte (whatever runs it holds: it runs across sessions; regenerate after the board
    changes: replace the text between the box-board markers with it), on the mpc-boxes
    protocol."""
    from kcpo_gym.leaderboard import PRESETS
    from kcpo_gym.leaderboard.report import box_board_section

    protocol = json.loads((BOXES / "leaderboard.json").read_text())["protocol"]
    preset = PRESETS["mpc-boxes"]
    assert protocol["data"] == "mpc-boxes" and protocol["epochs"] == preset["epochs"]
    assert protocol["batch_size"] == preset["batch_size"]
    assert list(protocol["seeds"]) == list(preset["seeds"])
    assert protocol["families"]["names"] == list(preset["families"])
    assert between(README, *BOX_BOARD) == "\n" + box_board_section(BOXES, "kcpo")


def _box_table() -> list[dict[str, str]]:
    section = between(README, *BOX_BOARD)
    lines = [line for line in section.splitlines() if line.startswith("| ")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in line.strip("|").split("|"))))
            for line in lines[1:]]


def test_the_box_words_read_back_from_the_table():
    """Read back from the README's own table: per family outside the training range and env,
    the words call the leader bold exactly where its cell is bold and a tie where it is ≈;
    kcpo's count of bold, tied and behind cells is its success cells' marks; and each blind
    row's count of cells whose gap is smaller when it reads the box is the table's."""
    from kcpo_gym.envs.box_families import outside_training
    from kcpo_gym.leaderboard.report import ENV_NAMES

    rows = [r for r in _box_table() if outside_training(r["family"])]
    words = " ".join(between(README, "<!-- box-words: start -->",
                             "<!-- box-words: end -->").split())
    assert rows and set(ENV_NAMES.values()) >= {r["env"] for r in rows}
    marks = {"bold": 0, "tie": 0, "behind": 0}
    for r in rows:
        bullet = words.split(f"**Success under `{r['family']}`**: ")[1].split("- **")[0]
        clause = bullet.split(f"{r['env']}: ")[1].split("; ")[0]
        leader = r["leader: success"]
        if "**" in leader:
            assert clause.endswith("bold") or ", bold (" in clause, (r, clause)
        elif leader.endswith("≈"):
            assert clause.startswith("a tie led by"), (r, clause)
        kcpo = r["kcpo: success"]
        if kcpo != "–" and "(the only row so far)" not in clause:
            marks["bold" if "**" in kcpo else "tie" if kcpo.endswith("≈") else "behind"] += 1
    total = sum(marks.values())
    assert (f"Of its {total} (env, family) cells it is bold on {marks['bold']}, tied for the "
            f"lead on {marks['tie']} and behind the leader on {marks['behind']}") in words

    def estimate(cell: str) -> float:
        return float(cell.strip("*").split(" [")[0])

    for column in [c for c in rows[0] if c.endswith("+box") and "gap" in c]:
        blind = column.split(" gap:")[0]
        pairs = [r[column].split(" → ") for r in rows if r[column] != "–"]
        if not pairs:
            continue
        smaller = sum(estimate(b) < estimate(a) for a, b in pairs)
        assert f"{blind} on {smaller} of {len(pairs)} (" in words, (blind, smaller, len(pairs))
