"""``leaderboard.html``: one self-contained page of a board, readable offline.

```python
from kcpo_gym.leaderboard.html import write_html
write_html("leaderboards/paper-T10")     # -> leaderboards/paper-T10/leaderboard.html
```

The page holds, in one file with no network reference (figures as ``data:`` URIs, the style
and the script inline, a Content-Security-Policy that forbids anything else):

- the table of ``leaderboard.md`` (:func:`kcpo_gym.leaderboard.report.markdown_table`):
  the closed-loop columns first (success, median relative cost, score), each with its
  stratified interval, the others the mean with its ci95 over seeds (``n`` shown where it is
  below the row's ``n_seeds``), every number by
  :func:`~kcpo_gym.leaderboard.report.format_number`; green marks per env and column by
  :func:`~kcpo_gym.leaderboard.report.column_marks`, decided on the shown intervals (bold: the
  leader, its interval disjoint from every other row's; ≈: the leader and every row whose
  interval overlaps the leader's); the paper's published MSEs beside
  ours; a click on a column header sorts the rows by it (numerically on the shown value,
  missing values last; a second click reverses the order);
- under each row, a details row opened by its ▸ button: the config, the versions, the dataset
  id and sha256, the seeds, the platform, whether the runs were reused from a baseline, every
  metric's median, ci95 over seeds and stratified interval, and the failed runs with their errors;
- the paper's reference numbers, and the figures of each env (``figures/<env-short>_*.png``)
  and those across envs.

Figures are re-encoded as 256-colour palette PNGs when that is smaller (matplotlib plots have
few colours: visually the same, about a third of the bytes); the files under ``figures/`` are
left as they are. The page is a function of the board, its runs and its figures only (no
timestamp), so regenerating an unchanged board gives the same bytes.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

from kcpo_gym.leaderboard.report import (
    EXPERT_METRICS,
    HIGHER_IS_BETTER,
    MARKS_LEGEND,
    SEED_RESAMPLES,
    TABLE_METRICS,
    cell_interval,
    cell_text,
    column_marks,
)
from kcpo_gym.leaderboard.report import format_number as _fmt
from kcpo_gym.leaderboard.schema import BOARD_FORMAT, RUN_FORMAT, SCALAR_METRICS
from kcpo_gym.leaderboard.statistics import RESAMPLES

__all__ = ["HTML_NAME", "render_html", "write_html"]

HTML_NAME = "leaderboard.html"

#: Per-env figures in this order (then any other ``<env-short>_*.png``, by name).
_FIGURE_ORDER = ("closed_loop_curve", "mse", "ood_curve", "learning")

_CSS = """
body{font:13px/1.4 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:1.5em auto;
max-width:1500px;padding:0 1em;color:#1b1f24;background:#fff}
h1{font-size:1.5em;margin:.2em 0}h2{font-size:1.2em;margin:1.6em 0 .4em;border-bottom:1px solid
#d0d7de}h3{font-size:1.05em;margin:1.2em 0 .3em}
.protocol{color:#444}.note{color:#57606a;font-size:.9em;max-width:1100px}
.wrap{overflow-x:auto}
table{border-collapse:collapse;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d0d7de;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#f3f5f7;position:sticky;top:0;white-space:normal;vertical-align:bottom}
th button{all:unset;cursor:pointer;font-weight:600}
th[aria-sort=ascending] button::after{content:" \\25B2"}
th[aria-sort=descending] button::after{content:" \\25BC"}
td.text,th.text{text-align:left}
tbody.group:nth-of-type(even) tr.row{background:#fafbfc}
tr.row:hover{background:#eef4ff}
td.best{font-weight:700;background:#e6f4ea}td.tie{background:#f4f8ec}
td.miss{color:#8c959f;text-align:center}
.paper{color:#57606a;background:#f8f8f8}
.flag{font-size:.8em;border-radius:3px;padding:0 4px;margin-left:4px}
.flag.failed{background:#ffebe9;color:#a40e26}.flag.reused{background:#ddf4ff;color:#0a3069}
button.toggle{cursor:pointer;border:1px solid #d0d7de;background:#fff;border-radius:3px;
padding:0 5px;margin-right:5px;font-size:.85em}
tr.details>td{text-align:left;white-space:normal;background:#fcfcfd;padding:8px 12px}
.details-grid{display:grid;grid-template-columns:repeat(auto-fit,minmax(300px,1fr));gap:10px}
.details-grid h4{margin:0 0 4px;font-size:.95em}
pre{margin:0;font-size:12px;white-space:pre-wrap;word-break:break-all;background:#f6f8fa;
padding:4px 6px;border-radius:3px}
table.inner th,table.inner td{font-size:12px;padding:1px 5px}
.figs{display:flex;flex-wrap:wrap;gap:12px;align-items:flex-start}
figure{margin:0}figure img{max-width:100%;height:auto;border:1px solid #eaeef2}
figcaption{font-size:.8em;color:#57606a}
"""

_JS = """
(function () {
  "use strict";
  var table = document.getElementById("board");
  function key(group, col, numeric) {
    var cell = group.querySelector('tr.row > td[data-col="' + col + '"]');
    if (!cell || !cell.hasAttribute("data-v")) return null;
    var v = cell.getAttribute("data-v");
    if (!numeric) return v;
    var x = parseFloat(v);
    return isFinite(x) ? x : null;
  }
  function sortBy(th) {
    var col = th.getAttribute("data-col"), numeric = th.getAttribute("data-type") === "num";
    var dir = th.getAttribute("aria-sort") === "ascending" ? -1 : 1;
    var groups = Array.prototype.slice.call(table.tBodies);
    groups.sort(function (a, b) {
      var va = key(a, col, numeric), vb = key(b, col, numeric), c = 0;
      if (va === null || vb === null) {
        c = (va === null ? 1 : 0) - (vb === null ? 1 : 0);  // missing values last, both ways
      } else {
        c = dir * (numeric ? va - vb : va.localeCompare(vb));
      }
      return c || (+a.getAttribute("data-i")) - (+b.getAttribute("data-i"));
    });
    groups.forEach(function (g) { table.appendChild(g); });
    table.querySelectorAll("thead th[data-col]").forEach(function (h) {
      h.removeAttribute("aria-sort");
    });
    th.setAttribute("aria-sort", dir === 1 ? "ascending" : "descending");
  }
  table.querySelectorAll("thead th[data-col]").forEach(function (th) {
    th.addEventListener("click", function () { sortBy(th); });
  });
  table.querySelectorAll("button.toggle").forEach(function (b) {
    b.addEventListener("click", function (ev) {
      ev.stopPropagation();
      var details = b.closest("tbody").querySelector("tr.details");
      var open = b.getAttribute("aria-expanded") !== "true";
      details.hidden = !open;
      b.setAttribute("aria-expanded", open ? "true" : "false");
      b.textContent = open ? "\\u25BE" : "\\u25B8";
    });
  });
})();
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num_attr(x: float) -> str:
    return repr(float(x))


def _usable(stat: Any) -> bool:
    return (isinstance(stat, dict) and isinstance(stat.get("mean"), (int, float))
            and math.isfinite(stat["mean"]))


def _cell_title(stat: dict[str, Any]) -> str:
    parts = []
    if isinstance(stat.get("std"), (int, float)):
        parts.append(f"std over seeds {_fmt(stat['std'])}")
    if isinstance(stat.get("median"), (int, float)):
        parts.append(f"median {_fmt(stat['median'])}")
    ci = stat.get("ci95")
    if isinstance(ci, list) and len(ci) == 2:
        parts.append(f"ci95 over seeds [{_fmt(ci[0])}, {_fmt(ci[1])}]")
    iv = stat.get("interval")
    if isinstance(iv, dict) and iv.get("reason"):
        parts.append(f"interval: {iv['reason']}")
    if "n" in stat:
        parts.append(f"n={stat['n']}")
    if stat.get("n_null"):
        parts.append(f"{stat['n_null']} null")
    return ", ".join(parts)


def _png_data_uri(data: bytes) -> str:
    """``data:image/png;base64,...``, re-encoded as a 256-colour palette PNG when smaller."""
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data)) as im:
            rgb = im.convert("RGB")
        buf = io.BytesIO()
        rgb.quantize(256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
        if len(buf.getvalue()) < len(data):
            data = buf.getvalue()
    except Exception:  # noqa: BLE001 - not a PNG PIL reads: embed the bytes unchanged
        pass
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _unique(values: list[Any]) -> list[Any]:
    out: list[Any] = []
    seen: set[str] = set()
    for v in values:
        k = json.dumps(v, sort_keys=True, default=str)
        if k not in seen:
            seen.add(k)
            out.append(v)
    return out


def _kv(obj: Any) -> str:
    """A dict as an inner two-column table (nested values as JSON); anything else as JSON."""
    if isinstance(obj, dict) and obj:
        rows = "".join(
            f'<tr><th class="text">{_e(k)}</th><td class="text">'
            f"{_e(v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str))}"
            "</td></tr>" for k, v in obj.items())
        return f'<table class="inner">{rows}</table>'
    return f"<pre>{_e(json.dumps(obj, indent=1, sort_keys=True, default=str))}</pre>"


def _per_seed(runs: list[dict[str, Any]], key: str) -> str:
    """One value per distinct ``run[key]`` (all seeds agree: once; else per seed)."""
    vals = [r.get(key) for r in runs if r.get(key) is not None]
    uniq = _unique(vals)
    if not uniq:
        return '<span class="miss">not recorded</span>'
    if len(uniq) == 1:
        return _kv(uniq[0])
    return "".join(f"<div>seed {_e(r.get('seed'))}: {_kv(r.get(key))}</div>"
                   for r in runs if r.get(key) is not None)


def _reused(run: dict[str, Any]) -> bool:
    """Whether a run file was copied from a baseline board (``reused`` or ``reused_from``)."""
    return bool(run.get("reused") or run.get("reused_from"))


def _details(row: dict[str, Any], runs: list[dict[str, Any]], reused: bool) -> str:
    ok = [r for r in runs if r.get("status", "ok") != "failed"]
    failed = [r for r in runs if r.get("status") == "failed"]
    seeds = row.get("seeds") or sorted({r.get("seed") for r in ok}, key=str)
    datasets = _unique([(r.get("dataset_id"), r.get("dataset_sha256")) for r in runs])
    ds_html = "".join(
        f"<div><code>{_e(d if d is not None else 'unknown')}</code><br>sha256 "
        f"<code>{_e(s) if s else 'not recorded'}</code></div>" for d, s in datasets) \
        or '<span class="miss">not recorded</span>'
    reused_runs = [r.get("seed") for r in runs if _reused(r)]
    sources = _unique([r["reused_from"] for r in runs if isinstance(r.get("reused_from"), str)])
    reused_text = ("reused from the baseline board" if reused else "run here")
    if reused_runs and not reused:
        reused_text = f"seeds {', '.join(map(str, reused_runs))} reused from the baseline board"
    if sources:
        reused_text += f" ({', '.join(sources)})"
    epochs = _unique([r.get("epochs") for r in runs if r.get("epochs") is not None])
    tracks = _unique([r.get("tracks") for r in runs if r.get("tracks")])

    stats = []
    names = [m for m in SCALAR_METRICS if m in row["metrics"]]
    names += [m for m in row["metrics"] if m not in names]
    for name in names:
        s = row["metrics"].get(name)
        if not isinstance(s, dict):
            continue
        if _usable(s):
            ci = s.get("ci95") or [None, None]
            std = s.get("std") or 0.0
            cells = [_fmt(s["mean"], std), _fmt(std, std),
                     _fmt(s["median"], std) if isinstance(s.get("median"), (int, float))
                     else "–",
                     f"[{_fmt(ci[0], std)}, {_fmt(ci[1], std)}]" if None not in ci else "–"]
        else:
            cells = ["–"] * 4
        iv = s.get("interval")
        if isinstance(iv, dict):
            shown = cell_text({"interval": iv, "mean": None}, 0)
            cells.append(shown if iv.get("resamples") else iv.get("reason", "–"))
        else:
            cells.append("–")
        cells += [str(s.get("n", "–")), str(s.get("n_null", "–"))]
        stats.append(f'<tr><th class="text">{_e(name)}</th>'
                     + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    stats_html = ('<table class="inner"><tr><th class="text">metric</th><th>mean</th>'
                  "<th>std</th><th>median</th><th>ci95 over seeds</th>"
                  "<th>stratified interval (seeds, then episodes)</th><th>n</th>"
                  "<th>n_null</th></tr>"
                  + "".join(stats) + "</table>") if stats else ""

    parts = [
        ("Runs", f"<div>horizon {_e(row.get('horizon'))}; seeds "
                 f"{_e(', '.join(map(str, seeds)) or 'none')}"
                 f"{'; epochs ' + _e(', '.join(map(str, epochs))) if epochs else ''}</div>"
                 f"<div>{_e(reused_text)}</div>"
                 + (f"<div>tracks {_e(', '.join(tracks[0]))}</div>" if len(tracks) == 1 else "")),
        ("Dataset", ds_html),
        ("Config", _per_seed(ok or runs, "config")),
        ("Versions", _per_seed(ok or runs, "versions")),
        ("Platform", _per_seed(ok or runs, "platform")),
    ]
    if not failed and row.get("failed_seeds"):
        parts.append((f"Failed runs ({len(row['failed_seeds'])})",
                      f"<div>seeds {_e(', '.join(map(str, row['failed_seeds'])))} (their run "
                      "files are not here)</div>"))
    if failed:
        parts.append((f"Failed runs ({len(failed)})", "".join(
            f"<div>seed {_e(r.get('seed'))}: <pre>{_e(r.get('error', 'no error recorded'))}</pre>"
            "</div>" for r in failed)))
    if stats_html:
        parts.append(("Metrics over seeds", stats_html))
    return '<div class="details-grid">' + "".join(
        f"<section><h4>{_e(title)}</h4>{body}</section>" for title, body in parts) + "</div>"


def _short_name(env_id: str, runs: list[dict[str, Any]]) -> str:
    for r in runs:
        ds = r.get("dataset_id")
        if isinstance(ds, str) and "/" in ds:
            return ds.split("/", 1)[0]
    try:
        from kcpo_gym.envs import system

        return system(env_id).short_name
    except Exception:  # noqa: BLE001 - an env this install does not know: its id
        return env_id.split("/")[-1].lower()


def render_html(board: dict[str, Any], runs: list[dict[str, Any]] | None = None,
                figures: dict[str, bytes] | None = None) -> str:
    """The page of ``board`` (leaderboard.json), its run files and its figures
    (``{file name: PNG bytes}``) as one HTML string."""
    runs = list(runs or [])
    figures = dict(figures or {})
    rows: list[dict[str, Any]] = list(board.get("rows", []))
    proto = board.get("protocol", {}) or {}
    paper = {(r.get("env_id"), r.get("policy")): r for r in board.get("reference", []) or []}
    runs_by: dict[tuple[Any, Any, Any], list[dict[str, Any]]] = defaultdict(list)
    for r in runs:
        runs_by[(r.get("env_id"), r.get("policy"), r.get("horizon"))].append(r)
    for group in runs_by.values():
        group.sort(key=lambda r: r.get("seed") if isinstance(r.get("seed"), int) else -1)

    cols = [m for m in TABLE_METRICS if any(m in r.get("metrics", {}) for r in rows)]
    by_env: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        by_env[row["env_id"]].append(row)
    marks = {env: {m: dict(zip((id(r) for r in env_rows), column_marks(env_rows, m)))
                   for m in cols} for env, env_rows in by_env.items()}

    # -- the table ---------------------------------------------------------------------------
    head = ['<th class="text" data-col="env" data-type="text"><button type="button">env'
            "</button></th>",
            '<th class="text" data-col="policy" data-type="text"><button type="button">'
            "policy</button></th>",
            '<th data-col="seeds" data-type="num"><button type="button">seeds</button></th>']
    for m in cols:
        arrow = "↑" if m in HIGHER_IS_BETTER else "↓"
        better = "higher" if m in HIGHER_IS_BETTER else "lower"
        head.append(f'<th data-col="{_e(m)}" data-type="num" title="{better} is better">'
                    f'<button type="button">{_e(m).replace("_", "_<wbr>")} {arrow}</button></th>')
    for m in ("mse_test", "mse_test_ood"):
        head.append(f'<th class="paper" data-col="paper_{m}" data-type="num" '
                    f'title="the paper\'s published value"><button type="button">paper '
                    f'{m.replace("_", "_<wbr>")}</button></th>')
    ncols = len(head)
    bodies = []
    for i, row in enumerate(rows):
        key = (row["env_id"], row["policy"], row.get("horizon"))
        members = runs_by.get(key, [])
        n_seeds = int(row.get("n_seeds", 0))
        failed = [r for r in members if r.get("status") == "failed"]
        n_failed = row.get("n_failed")
        if not isinstance(n_failed, int):
            n_failed = len(failed)
        reused = bool(row.get("reused")) or (bool(members) and all(_reused(r) for r in members))
        flags = ""
        if n_failed:
            flags += f'<span class="flag failed">{n_failed} failed</span>'
        if reused:
            flags += '<span class="flag reused">reused</span>'
        cells = [
            f'<td class="text" data-col="env" data-v="{_e(row["env_id"])}">'
            f'<button type="button" class="toggle" aria-expanded="false" '
            f'title="details">▸</button>{_e(row["env_id"])}</td>',
            f'<td class="text" data-col="policy" data-v="{_e(row["policy"])}">'
            f'{_e(row["policy"])} (T={_e(row.get("horizon"))}){flags}</td>',
            f'<td data-col="seeds" data-v="{n_seeds}">{n_seeds}</td>']
        for m in cols:
            s = row["metrics"].get(m)
            shown = cell_interval(s)
            if shown is None or not math.isfinite(shown[0]) and not _usable(s):
                text = "– (n=0)" if isinstance(s, dict) else "–"
                title = f' title="{_e(s["n_null"])} null"' if isinstance(s, dict) \
                    and s.get("n_null") else ""
                cells.append(f'<td class="miss" data-col="{_e(m)}"{title}>{text}</td>')
                continue
            mark = marks[row["env_id"]][m][id(row)]
            cls = {"best": ' class="best"', "tie": ' class="tie"'}.get(mark, "")
            text = _e(cell_text(s, n_seeds))
            if mark == "tie":
                numbers, sep, note = text.partition(" (n=")
                text = (f'{numbers} <span class="tie-mark" title="tied for the best">≈</span>'
                        + (f" (n={note}" if sep else ""))
            cells.append(f'<td{cls} data-col="{_e(m)}" data-v="{_num_attr(shown[0])}" '
                         f'title="{_e(_cell_title(s))}">{text}</td>')
        ref = paper.get((row["env_id"], row["policy"]))
        for m in ("mse_test", "mse_test_ood"):
            v = ref.get(m) if ref else None
            if isinstance(v, (int, float)):
                cells.append(f'<td class="paper" data-col="paper_{m}" '
                             f'data-v="{_num_attr(v)}">{_e(_fmt(v))}</td>')
            else:
                cells.append(f'<td class="paper miss" data-col="paper_{m}">–</td>')
        bodies.append(
            f'<tbody class="group" data-i="{i}" data-env="{_e(row["env_id"])}" '
            f'data-policy="{_e(row["policy"])}"><tr class="row">{"".join(cells)}</tr>'
            f'<tr class="details" hidden><td colspan="{ncols}">'
            f"{_details(row, members, reused)}</td></tr></tbody>")
    table = (f'<div class="wrap"><table id="board"><thead><tr>{"".join(head)}</tr></thead>'
             f'{"".join(bodies)}</table></div>')

    # -- the paper's numbers -----------------------------------------------------------------
    ref_envs = list(dict.fromkeys(r.get("env_id") for r in board.get("reference", []) or []))
    ref_pols = list(dict.fromkeys(r.get("policy") for r in board.get("reference", []) or []))
    reference = ""
    if ref_envs:
        lines = []
        for env in ref_envs:
            cells = []
            for pol in ref_pols:
                r = paper.get((env, pol))
                cells.append("<td>–</td>" if r is None else
                             f"<td>{_e(_fmt(r['mse_test']))} / {_e(_fmt(r['mse_test_ood']))}"
                             "</td>")
            lines.append(f'<tr><th class="text">{_e(env)}</th>{"".join(cells)}</tr>')
        reference = (
            "<h2>The paper's published numbers</h2>"
            '<p class="note">Final-epoch test imitation MSE over 10 seeds, in-dist / OOD box. '
            "Its data and dynamics differ from ours: a reference, not a target.</p>"
            '<table><thead><tr><th class="text">env</th>'
            + "".join(f"<th>{_e(p)}</th>" for p in ref_pols)
            + f'</tr></thead><tbody>{"".join(lines)}</tbody></table>')

    # -- the data's experts in the same closed loop -------------------------------------------
    expert_html = ""
    if board.get("experts"):
        keys = EXPERT_METRICS
        lines = []
        for x in board["experts"]:
            lines.append(f'<tr><th class="text">{_e(x.get("env_id"))}</th>'
                         f'<td class="text">{_e(x.get("expert"))} ({_e(x.get("dataset_id"))})'
                         "</td>" + "".join(f"<td>{_e(_fmt(x.get(k)))}</td>" for k in keys)
                         + "</tr>")
            if x.get("step_ms_compiled") is not None:  # the same MPC, compiled (compute.py)
                lines.append(f'<tr><th class="text">{_e(x.get("env_id"))}</th>'
                             f'<td class="text">{_e(x.get("expert"))}, compiled</td>'
                             + "<td>〃</td>" * (len(keys) - 1)
                             + f"<td>{_e(_fmt(x['step_ms_compiled']))}</td></tr>")
        expert_html = (
            "<h2>The data's expert in the same closed loop</h2>"
            '<p class="note">The controller that made each env\'s data, scored like the '
            "policies (100 where it is the best reference); ms per control step at batch 1, "
            "one thread.</p>"
            '<table><thead><tr><th class="text">env</th><th class="text">expert</th>'
            + "".join(f"<th>{_e(k)}</th>" for k in keys)
            + f'</tr></thead><tbody>{"".join(lines)}</tbody></table>')

    families_html = _families_html(board)

    # -- figures -----------------------------------------------------------------------------
    def fig_html(names: list[str]) -> str:
        return '<div class="figs">' + "".join(
            f'<figure><img alt="{_e(n)}" src="{_png_data_uri(figures[n])}">'
            f"<figcaption>{_e(n)}</figcaption></figure>" for n in names) + "</div>"

    left = set(figures)
    fig_sections = []
    for env in by_env:
        short = _short_name(env, [r for k, g in runs_by.items() if k[0] == env for r in g])
        mine = sorted((n for n in left if n.startswith(f"{short}_")),
                      key=lambda n: (_FIGURE_ORDER.index(n[len(short) + 1:-4])
                                     if n[len(short) + 1:-4] in _FIGURE_ORDER
                                     else len(_FIGURE_ORDER), n))
        left -= set(mine)
        if mine:
            fig_sections.append(f"<h3>{_e(env)}</h3>{fig_html(mine)}")
    if left:
        fig_sections.append(f"<h3>Across envs</h3>{fig_html(sorted(left))}")
    figures_html = ("<h2>Figures</h2>" + "".join(fig_sections)) if fig_sections else ""

    # -- the page ----------------------------------------------------------------------------
    def plist(key: str) -> str:
        v = proto.get(key)
        return ", ".join(map(str, v)) if isinstance(v, list) else str(v)

    facts = [f"{plist('epochs')} epochs", f"horizon {plist('horizon')}",
             f"seeds {plist('seeds')}", f"tracks {plist('tracks')}"]
    if proto.get("dataset_ids"):
        facts.append(f"datasets {plist('dataset_ids')}")
    if "runs" in proto:
        facts.append(f"{proto['runs']} runs ({proto.get('runs_reused', 0)} reused)")
    if proto.get("partial"):
        facts.append(f"partial: {proto['partial']}")
    if proto.get("unpublished_data"):
        from kcpo_gym.leaderboard.report import unpublished_note

        facts.append(unpublished_note(proto).strip())
    if isinstance(proto.get("wall_s"), (int, float)):
        facts.append(f"wall {proto['wall_s']:.0f} s")
    n_failed_all = sum(1 for r in runs if r.get("status") == "failed")
    if n_failed_all:
        facts.append(f"{n_failed_all} failed runs")
    title = f"kcpo-gym leaderboard: {len(by_env)} envs × {len(proto.get('policies') or [])} " \
            "policies"
    csp = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
           "script-src 'unsafe-inline'")
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{csp}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        '<link rel="icon" href="data:,">',
        f"<title>{_e(title)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="protocol">{_e("; ".join(facts))}.</p>',
        "<h2>Leaderboard</h2>",
        f'<p class="note">Closed-loop cells: value [95% interval], a stratified bootstrap over '
        f"seeds, then episodes within each seed ({RESAMPLES} resamples); other cells: mean "
        f"[95% interval], a percentile bootstrap of the mean over seeds ({SEED_RESAMPLES:,} "
        "resamples); every number to the digits its interval supports (n: the seeds with a "
        "value, shown where fewer than the row's seeds; hover a cell for its std, median and "
        f"ci95 over seeds). Green, {_e(MARKS_LEGEND)} (↓ lowest, ↑ highest is better). Relative "
        "cost: J_i / J_expert,i − 1 per episode against the data's expert from the same start "
        "(a diverged episode counts as the worst, ∞). Closed-loop score: 0 = the better of "
        "random actions and doing nothing, 100 = the best reference controller. The paper "
        "columns are its published test MSEs. Click a header to sort (again to reverse), ▸ "
        "for a row's details.</p>",
        table,
        expert_html,
        *([families_html] if families_html else []),
        reference,
        figures_html,
        f"<script>{_JS}</script>",
        "</body></html>",
        ""])


def _families_html(board: dict[str, Any]) -> str:
    """The box families' tables (:func:`~.report.families_table`, the same cells and marks) as
    HTML; ``""`` for a board without families."""
    import re

    from kcpo_gym.leaderboard.report import families_table

    text = families_table(board)
    if not text:
        return ""
    out, rows, head = ["<h2>Box families</h2>"], [], None

    def flush() -> None:
        nonlocal rows, head
        if head is not None:
            out.append("<table><thead><tr>" + "".join(f"<th>{_e(c)}</th>" for c in head)
                       + "</tr></thead><tbody>" + "".join(
                           "<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>"
                           for r in rows) + "</tbody></table>")
        rows, head = [], None

    for line in text.splitlines():
        if not line.startswith("|"):
            flush()
            if line.strip():
                out.append(f'<p class="note">{_e(line)}</p>')
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if head is None:
            head = cells
        elif not all(set(c) <= {"-"} for c in cells):
            rows.append([re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", _e(c)) for c in cells])
    flush()
    return "".join(out)


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def write_html(out_dir: str | os.PathLike[str], board: dict[str, Any] | None = None,
               runs: list[dict[str, Any]] | None = None,
               out: str | os.PathLike[str] | None = None) -> Path:
    """Write the page of the board in ``out_dir`` to ``out`` (default
    ``out_dir/leaderboard.html``); returns its path.

    ``board`` (default: ``out_dir/leaderboard.json``), ``runs`` (default: every valid
    ``out_dir/runs/*.json``) and the figures (``out_dir/figures/*.png``) are read when not
    given.
    """
    out_dir = Path(out_dir)
    if board is None:
        path = out_dir / "leaderboard.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no leaderboard here")
        try:
            board = _read_json(path)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(board, dict) or board.get("format") != BOARD_FORMAT:
            raise ValueError(f"{path}: not a kcpo-gym leaderboard")
    if runs is None:
        runs = []
        for path in sorted((out_dir / "runs").glob("*.json")):
            try:
                run = _read_json(path)
            except (OSError, ValueError):
                continue
            if isinstance(run, dict) and run.get("format") == RUN_FORMAT:
                runs.append(run)
    figures = {p.name: p.read_bytes() for p in sorted((out_dir / "figures").glob("*.png"))}
    from kcpo_gym.core.files import write_text

    target = Path(out) if out is not None else out_dir / HTML_NAME
    return write_text(target, render_html(board, runs, figures))
