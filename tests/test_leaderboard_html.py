"""``leaderboard.html`` in a real headless browser (Debian's chromium and chromium-driver,
selenium), plus its self-containment, escaping, the ``show --html`` command and the committed
paper board's page.

The board is synthetic (hand-made run dicts through ``report.aggregate``, no training): two envs
by three policies, three seeds, one metric missing from one row, one failed run, one row reused.
Chromium missing is a failure, not a skip: ``.ci/run`` installs it.
"""

from __future__ import annotations

import io
import json
import re
import shutil
from pathlib import Path

import pytest
from PIL import Image, ImageDraw
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By

from kcpo_gym.cli import main
from kcpo_gym.leaderboard.html import HTML_NAME, render_html, write_html
from kcpo_gym.leaderboard.report import aggregate

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "leaderboards" / "paper-T10"

ENVS = {"KCPO/Pendulum-v0": "pendulum", "KCPO/Reacher-v0": "reacher"}
POLICIES = ("kcpo", "rnn", "mine")
SEEDS = (0, 1, 2)
#: mean test MSE per (env, policy): distinct, and not in table order, so a sort moves rows
MSE = {("KCPO/Pendulum-v0", "kcpo"): 0.30, ("KCPO/Pendulum-v0", "rnn"): 0.05,
       ("KCPO/Pendulum-v0", "mine"): 2.0, ("KCPO/Reacher-v0", "kcpo"): 0.7,
       ("KCPO/Reacher-v0", "rnn"): None}  # None: the metric is missing from that row
SCRIPT = "<script>alert('x')</script>"


def _runs() -> list[dict]:
    runs = []
    for env_id, short in ENVS.items():
        for policy in POLICIES:
            for seed in SEEDS:
                failed = (env_id, policy, seed) == ("KCPO/Reacher-v0", "mine", 2)
                metrics: dict = {}
                if not failed:
                    metrics = {"max_violation": 0.0, "success_test": 0.1 * seed,
                               "closed_loop_score_test": None if seed == 0 else 50.0 + seed}
                    mse = MSE.get((env_id, policy), 1.0 + 0.5 * seed)
                    if mse is not None:
                        metrics["mse_test"] = mse * (1 + 0.1 * (seed - 1))
                        metrics["mse_test_ood"] = 10 * mse
                run = {"format": "kcpo-gym-run", "format_version": 1, "env_id": env_id,
                       "policy": policy, "horizon": 10, "seed": seed, "epochs": 3,
                       "dataset_id": f"{short}/boxddp-T10-v0",
                       "dataset_sha256": "ab" * 32, "tracks": ["imitation"],
                       "config": {"hidden_dim": 8, "note": SCRIPT},
                       "versions": {"kcpo_gym": "0.1.0", "torch": "2.3"},
                       "platform": {"cpu_model": "Test CPU", "cores": 2},
                       "metrics": metrics, "curves": {},
                       "checkpoint": f"checkpoints/{short}__{policy}__T10__seed{seed}"
                                     ".safetensors", "status": "ok"}
                if failed:
                    run.update(status="failed", error="RuntimeError: NaN in training")
                if policy == "rnn":
                    run["reused"] = True
                runs.append(run)
    return runs


def _png(colour: tuple[int, int, int]) -> bytes:
    im = Image.new("RGB", (160, 90), "white")
    draw = ImageDraw.Draw(im)
    draw.rectangle((10, 10, 70, 80), fill=colour)
    draw.line((80, 80, 150, 10), fill=(30, 30, 30), width=3)
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def board_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("board")
    runs = _runs()
    board = aggregate(runs, {"envs": list(ENVS), "policies": list(POLICIES),
                             "seeds": list(SEEDS), "epochs": 3, "horizon": 10,
                             "tracks": ["imitation"], "runs": len(runs), "runs_reused": 6})
    (out / "leaderboard.json").write_text(json.dumps(board), encoding="utf-8")
    (out / "runs").mkdir()
    for r in runs:
        name = f"{ENVS[r['env_id']]}__{r['policy']}__T10__seed{r['seed']}.json"
        (out / "runs" / name).write_text(json.dumps(r), encoding="utf-8")
    (out / "figures").mkdir()
    for name, colour in (("pendulum_mse.png", (31, 119, 180)), ("reacher_mse.png", (255, 127, 14)),
                         ("closed_loop_scores.png", (44, 160, 44))):
        (out / "figures" / name).write_bytes(_png(colour))
    write_html(out)
    return out


@pytest.fixture(scope="module")
def driver():
    assert CHROMIUM.is_file() and CHROMEDRIVER.is_file(), (
        "headless chromium is needed: apt-get install chromium chromium-driver (.ci/run does)")
    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000"):
        options.add_argument(arg)
    options.binary_location = str(CHROMIUM)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    try:
        yield drv
    finally:
        drv.quit()


def _open(driver, board_dir: Path) -> None:
    driver.get((board_dir / HTML_NAME).as_uri())
    driver.get_log("browser")  # later reads see only what happened after this


def _severe(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def _order(driver) -> list[tuple[str, str]]:
    return [(g.get_attribute("data-env"), g.get_attribute("data-policy"))
            for g in driver.find_elements(By.CSS_SELECTOR, "#board > tbody")]


def _column(driver, col: str) -> list[str]:
    return [td.text for td in driver.find_elements(
        By.CSS_SELECTOR, f'#board > tbody > tr.row > td[data-col="{col}"]')]


def _mean(text: str) -> float | None:
    return None if text.startswith("–") else float(text.split(" [")[0])


def test_no_console_error_and_images_decode(driver, board_dir):
    driver.get((board_dir / HTML_NAME).as_uri())
    assert _severe(driver) == []
    images = driver.find_elements(By.TAG_NAME, "img")
    assert len(images) == 3
    for img in images:  # a data URI the page's policy refused or could not decode has width 0
        assert driver.execute_script("return arguments[0].naturalWidth", img) == 160


def test_one_row_per_env_and_policy(driver, board_dir):
    _open(driver, board_dir)
    board = json.loads((board_dir / "leaderboard.json").read_text(encoding="utf-8"))
    expected = [(r["env_id"], r["policy"]) for r in board["rows"]]
    assert len(expected) == len(ENVS) * len(POLICIES)
    assert len(driver.find_elements(By.CSS_SELECTOR, "#board tr.row")) == len(expected)
    assert sorted(_order(driver)) == sorted(expected)
    assert len(set(_order(driver))) == len(expected)


def test_click_sorts_ascending_then_descending_missing_last(driver, board_dir):
    _open(driver, board_dir)
    board = json.loads((board_dir / "leaderboard.json").read_text(encoding="utf-8"))
    mean = {(r["env_id"], r["policy"]): r["metrics"]["mse_test"]["mean"]
            for r in board["rows"] if r["metrics"].get("mse_test", {}).get("mean") is not None}
    missing = [(r["env_id"], r["policy"]) for r in board["rows"]
               if (r["env_id"], r["policy"]) not in mean]
    assert missing == [("KCPO/Reacher-v0", "rnn")]
    header = driver.find_element(By.CSS_SELECTOR, '#board th[data-col="mse_test"]')

    header.click()
    assert _order(driver) == sorted(mean, key=mean.get) + missing
    values = [_mean(t) for t in _column(driver, "mse_test")]
    assert values[-1] is None and values[:-1] == sorted(values[:-1])
    assert values[0] < values[-2]
    assert header.get_attribute("aria-sort") == "ascending"

    header.click()
    assert _order(driver) == sorted(mean, key=mean.get, reverse=True) + missing
    values = [_mean(t) for t in _column(driver, "mse_test")]
    assert values[-1] is None and values[:-1] == sorted(values[:-1], reverse=True)
    assert header.get_attribute("aria-sort") == "descending"

    driver.find_element(By.CSS_SELECTOR, '#board th[data-col="policy"]').click()
    policies = [p for _, p in _order(driver)]
    assert policies == sorted(policies)
    assert _severe(driver) == []


def test_details_row_opens(driver, board_dir):
    _open(driver, board_dir)
    group = driver.find_element(
        By.CSS_SELECTOR, '#board > tbody[data-env="KCPO/Reacher-v0"][data-policy="mine"]')
    details = group.find_element(By.CSS_SELECTOR, "tr.details")
    assert not details.is_displayed()
    group.find_element(By.CSS_SELECTOR, "button.toggle").click()
    assert details.is_displayed()
    text = details.text
    for needle in ("reacher/boxddp-T10-v0", "ab" * 32, "Test CPU", "hidden_dim", SCRIPT,
                   "Failed runs (1)", "NaN in training", "seeds 0, 1, 2", "run here"):
        assert needle in text, needle
    assert "1 failed" in group.find_element(By.CSS_SELECTOR, "tr.row").text
    assert _severe(driver) == []


def test_screenshot_is_not_blank(driver, board_dir):
    _open(driver, board_dir)
    shot = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    colours = shot.getcolors(maxcolors=1 << 24)
    assert len(colours) > 50
    assert max(n for n, _ in colours) < 0.98 * shot.width * shot.height


def _check_self_contained(page: str) -> None:
    assert not re.search(r"https?://", page)
    assert not re.search(r"<script[^>]*\bsrc=", page)
    assert not re.search(r"<link[^>]*stylesheet", page)
    assert "@import" not in page and "url(" not in page
    for src in re.findall(r"<img[^>]*\bsrc=\"([^\"]*)\"", page):
        assert src.startswith("data:image/png;base64,")


def test_page_is_self_contained_and_escaped(board_dir):
    page = (board_dir / HTML_NAME).read_text(encoding="utf-8")
    _check_self_contained(page)
    assert page.count("<img ") == 3
    assert "<script>alert" not in page and "&lt;script&gt;alert(&#x27;x&#x27;)" in page
    # the cells read as the markdown table's: the mean and its ci95 over seeds (the interval
    # the marks compare) to the precision of the interval, (n=k) below the row's seeds
    assert "0.300 [0.270, 0.330]" in page and "51.50 [51.00, 52.00] " in page and "(n=2)" in page
    assert " ± " not in page.split('<table id="board">')[1].split("</table>")[0]


def test_show_html_writes_the_page(board_dir, tmp_path, capsys):
    d = tmp_path / "b"
    shutil.copytree(board_dir, d)
    (d / HTML_NAME).unlink()
    assert main(["leaderboard", "show", str(d), "--html"]) == 0
    assert capsys.readouterr().out.strip() == str(d / HTML_NAME)
    assert (d / HTML_NAME).read_bytes() == (board_dir / HTML_NAME).read_bytes()
    out = tmp_path / "sub" / "page.html"
    assert main(["leaderboard", "show", str(d), "--html", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out) and out.is_file()


def test_show_html_unwritable_out_is_one_line_exit_2(board_dir, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert main(["leaderboard", "show", str(board_dir), "--html", "--out",
                 str(blocker / "page.html")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "page.html" in err
    assert main(["leaderboard", "show", str(tmp_path), "--html"]) == 2  # not a board
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_committed_paper_board_page_is_current(tmp_path):
    """leaderboards/paper-T10/leaderboard.html is what write_html makes of that board today
    (regenerate: python -c 'from kcpo_gym.leaderboard.html import write_html;
    write_html("leaderboards/paper-T10")')."""
    fresh = write_html(PAPER, out=tmp_path / HTML_NAME).read_text(encoding="utf-8")
    board = json.loads((PAPER / "leaderboard.json").read_text(encoding="utf-8"))
    assert fresh.count('<tr class="row">') == len(board["rows"]) == 16
    _check_self_contained(fresh)
    assert (PAPER / HTML_NAME).read_text(encoding="utf-8") == fresh, (
        "leaderboards/paper-T10/leaderboard.html is stale: regenerate it with write_html")


def test_render_html_needs_no_runs_or_figures():
    board = aggregate([{"env_id": "KCPO/Pendulum-v0", "policy": "kcpo", "horizon": 10,
                        "seed": 0, "metrics": {"mse_test": 2e-4}}], {})
    page = render_html(board)
    assert page.count('<tr class="row">') == 1 and "2.00e-04 [2.00e-04, 2.00e-04]" in page
    assert "<img" not in page
