"""Each env page opens with its envs' animations, as Gymnasium's pages do: every page of
``docs/envs/`` (but the index) shows, before any other text, a GIF per env it documents, from
``docs/_static/envs/<short name>.gif`` (committed, rendered by ``docs/make_animations.py``;
never regenerated here); each is a real animation (several distinct frames, looping), small
(at most 240 px wide and 300 KB), and every env of ``kcpo_gym.envs.ENV_MODULES`` has one."""

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

import kcpo_gym  # noqa: F401  (registers the envs)
from kcpo_gym.envs import ENV_MODULES, system

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in (DOCS / "envs").glob("*.md") if p.name != "index.md")
IMAGE = re.compile(r"!\[(?P<alt>[^\]]*)\]\((?P<src>[^)\s]+\.gif)\)")
AUTOCLASS = re.compile(r"^\.\. autoclass:: (?P<module>[\w.]+)\.(?P<cls>\w+)\s*$", re.M)
MAX_BYTES = 300 * 1024
#: (module, env class) -> env id
IDS = {(module, cls): env_id for env_id, (module, cls, _) in ENV_MODULES.items()}


def _opening_images(page: Path) -> list[re.Match]:
    """The images between the page's title and its first paragraph of text."""
    lines = page.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("# "), page
    head = []
    for line in lines[1:]:
        if line.strip() and not IMAGE.fullmatch(line.strip()):
            break
        head.append(line)
    return [m for line in head for m in IMAGE.finditer(line)]


def test_every_env_page_is_checked():
    assert {p.stem for p in PAGES} == {"pendulum", "cartpole_swingup", "reacher",
                                       "differential_drive"}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.stem)
def test_an_env_page_opens_with_an_animation_of_each_of_its_envs(page):
    images = _opening_images(page)
    assert images, f"{page.name} does not open with an animation"
    documented = {IDS[m["module"], m["cls"]]
                  for m in AUTOCLASS.finditer(page.read_text(encoding="utf-8"))}
    assert documented and {m["alt"].split()[0] for m in images} == documented, page.name
    for m in images:
        env_id = m["alt"].split()[0]
        path = (page.parent / m["src"]).resolve()
        assert path.parent == DOCS / "_static" / "envs", m["src"]
        assert path.name == f"{system(env_id).short_name}.gif", (page.name, m["src"])
        assert path.is_file(), f"{page.name}: {m['src']} does not exist"
        assert path.stat().st_size <= MAX_BYTES, (path.name, path.stat().st_size)
        with Image.open(path) as gif:
            assert gif.format == "GIF" and gif.is_animated and gif.n_frames >= 10, path.name
            assert gif.width <= 240 and gif.info.get("loop") == 0, path.name
            frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)]
        assert len({f.tobytes() for f in frames}) >= 10, f"{path.name}: a still image"
        assert not np.array_equal(frames[0], frames[-1]), f"{path.name}: nothing moves"


def test_every_env_has_its_animation_on_a_page():
    shown = {m["alt"].split()[0] for page in PAGES for m in _opening_images(page)}
    assert shown == set(ENV_MODULES)
