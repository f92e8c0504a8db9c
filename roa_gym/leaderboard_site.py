"""A leaderboard as a static website: ``roa-gym leaderboard html OUT_DIR``.

:func:`write_site` reads a leaderboard CSV through :class:`roa_gym.leaderboard.Leaderboard` and writes::

    OUT_DIR/index.html          one table per task, sortable (click a header) and filterable (the search box)
    OUT_DIR/rows/<key>.html     a page per row: every column, its flags explained, its scorecard and ROA slice
    OUT_DIR/figures/*.png       the leaderboard figures (Leaderboard.plot) and the rows' ROA slices, copied
    OUT_DIR/scorecards/*.json   the rows' scorecards, copied (a row without one says so)

Every page is one HTML file with its CSS and JavaScript inline and only relative links: it works from
``file://`` with no server and no network (no CDN, no fonts, nothing fetched). The index reads its sort and
filter from the URL fragment, so a link (or a headless browser) can open it sorted: ``index.html#sort=radius``
(ascending), ``#sort=-radius`` (descending), ``#filter=sac`` or both, ``#sort=-radius&filter=cartpole``. Clicking
a header sorts its table and writes the fragment.

Example:
    >>> import os, tempfile
    >>> from roa_gym.leaderboard import Leaderboard
    >>> d = tempfile.mkdtemp()
    >>> lb = Leaderboard(os.path.join(d, "lb.csv"))
    >>> keys = lb.upsert([{"agent": "a", "agent_sha256": "ab12", "task": "cubic", "norm": "2", "T": 50,
    ...                    "delta": 0.01, "radius": 1.0, "r_lo": 1.0, "r_hi": 1.01, "seed": 0}])
    >>> index = write_site(lb.path, os.path.join(d, "site"), figures=False)
    >>> sorted(p.name for p in index.parent.iterdir()), (index.parent / "rows" / f"{keys[0]}.html").is_file()
    (['figures', 'index.html', 'rows', 'scorecards'], True)
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from roa_gym.errors import LeaderboardError
from roa_gym.leaderboard import Leaderboard, criterion_of_settings
from roa_gym.paths import file_part
from roa_gym.plots import FLAG_CODES
from roa_gym.search import FLAGS

#: The index's columns: (key, header, sort type). ``num`` columns sort by their number (an empty cell last).
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("agent", "agent", "text"), ("algo", "algo", "text"), ("norm", "norm", "text"), ("T", "T", "num"),
    ("delta", "δ", "num"), ("criterion", "criterion", "text"), ("radius", "radius [r_lo, r_hi]", "num"),
    ("return", "return", "num"), ("flags", "flags", "text"), ("links", "links", "none"),
)

#: The columns that sort by number (their cells get class "num": tabular figures, no wrap).
_NUM_COLUMNS = frozenset(k for k, _, t in COLUMNS if t == "num")

#: The columns' widths in percent (every task's table aligned).
_WIDTHS = (17, 5, 4, 4, 4, 15, 20, 10, 13, 8)

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2330;background:#f6f7f9}
header{background:#1d3557;color:#fff;padding:14px 24px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;font-size:13px;opacity:.85}main{padding:12px 24px 40px;max-width:1400px}
h2{font-size:18px;margin:26px 0 6px}h2 small{font-weight:normal;color:#5a6270;font-size:13px}
table{border-collapse:collapse;table-layout:fixed;background:#fff;box-shadow:0 1px 2px rgba(0,0,0,.08);
font-size:13px;width:100%}
th,td{padding:6px 9px;border-bottom:1px solid #e3e6ea;text-align:left;vertical-align:top}
th{background:#eef1f5;position:sticky;top:0;white-space:nowrap;overflow:hidden}td{overflow-wrap:anywhere}
th.sortable{cursor:pointer;user-select:none}
th.sortable:hover{background:#dde3ea}th[aria-sort=ascending]::after{content:" ▲"}
th[aria-sort=descending]::after{content:" ▼"}td.num{font-variant-numeric:tabular-nums;white-space:nowrap}
tr.hidden{display:none}.flag{display:inline-block;background:#fde8c8;color:#7a4100;border-radius:3px;
padding:0 5px;margin:1px 2px 1px 0;font-size:12px}.bracket{color:#5a6270}.none{color:#9aa1ab}
#filter{font-size:14px;padding:6px 10px;width:340px;border:1px solid #c3c9d2;border-radius:4px}
.toolbar{margin:14px 0 4px;display:flex;gap:14px;align-items:center;font-size:13px;color:#5a6270}
figure{display:inline-block;margin:8px 16px 8px 0;background:#fff;padding:8px;box-shadow:0 1px 2px rgba(0,0,0,.08)}
figure img{max-width:640px;height:auto;display:block}figcaption{font-size:12px;color:#5a6270;margin-top:4px}
dl.flags dt{font-weight:600;margin-top:6px}dl.flags dd{margin:2px 0 0 18px;font-size:13px}
a{color:#1f5fa8}table.kv{table-layout:auto}table.kv td:first-child{font-weight:600;width:200px;color:#3a4250}
"""

_JS = r"""
(function () {
  function cellValue(row, col, type) {
    var td = row.cells[col];
    var v = td.getAttribute('data-v');
    if (v === null) { v = td.textContent.trim(); }
    if (type === 'num') { var f = parseFloat(v); return isNaN(f) ? null : f; }
    return v.toLowerCase();
  }
  function sortTable(table, key, descending) {
    var ths = table.tHead.rows[0].cells, col = -1, type = 'text';
    for (var i = 0; i < ths.length; i++) {
      ths[i].removeAttribute('aria-sort');
      if (ths[i].getAttribute('data-key') === key) { col = i; type = ths[i].getAttribute('data-type'); }
    }
    if (col < 0) { return; }
    ths[col].setAttribute('aria-sort', descending ? 'descending' : 'ascending');
    var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = cellValue(a, col, type), y = cellValue(b, col, type);
      if (x === null && y === null) { return 0; }
      if (x === null) { return 1; }   // an empty cell last, either way
      if (y === null) { return -1; }
      var c = x < y ? -1 : (x > y ? 1 : 0);
      return descending ? -c : c;
    });
    rows.forEach(function (r) { body.appendChild(r); });
  }
  function state() {
    var out = {sort: null, filter: ''};
    location.hash.replace(/^#/, '').split('&').forEach(function (kv) {
      var p = kv.split('=');
      if (p[0] === 'sort' && p[1]) { out.sort = decodeURIComponent(p[1]); }
      if (p[0] === 'filter' && p[1]) { out.filter = decodeURIComponent(p[1]); }
    });
    return out;
  }
  function writeState(s) {
    var parts = [];
    if (s.sort) { parts.push('sort=' + encodeURIComponent(s.sort)); }
    if (s.filter) { parts.push('filter=' + encodeURIComponent(s.filter)); }
    history.replaceState(null, '', parts.length ? '#' + parts.join('&') : location.pathname);
  }
  function applyFilter(text) {
    var words = text.toLowerCase().split(/\s+/).filter(Boolean), shown = 0, total = 0;
    document.querySelectorAll('table.lb').forEach(function (t) {
      var visible = 0;
      Array.prototype.forEach.call(t.tBodies[0].rows, function (r) {
        var hay = r.textContent.toLowerCase() + ' ' + (t.getAttribute('data-task') || '').toLowerCase();
        var ok = words.every(function (w) { return hay.indexOf(w) >= 0; });
        r.classList.toggle('hidden', !ok);
        total++; if (ok) { shown++; visible++; }
      });
      t.closest('section').style.display = visible ? '' : 'none';
    });
    var n = document.getElementById('shown');
    if (n) { n.textContent = shown + ' of ' + total + ' rows'; }
  }
  function apply(s) {
    if (s.sort) {
      var desc = s.sort.charAt(0) === '-', key = desc ? s.sort.slice(1) : s.sort;
      document.querySelectorAll('table.lb').forEach(function (t) { sortTable(t, key, desc); });
    }
    var box = document.getElementById('filter');
    if (box && box.value !== s.filter) { box.value = s.filter; }
    applyFilter(s.filter);
  }
  document.addEventListener('DOMContentLoaded', function () {
    document.querySelectorAll('table.lb th.sortable').forEach(function (th) {
      th.addEventListener('click', function () {
        var s = state(), key = th.getAttribute('data-key');
        var numeric = th.getAttribute('data-type') === 'num';
        // first click: numbers largest first, text A to Z; a second click reverses
        var desc = s.sort === key ? true : (s.sort === '-' + key ? false : numeric);
        s.sort = (desc ? '-' : '') + key;
        writeState(s); apply(s);
      });
    });
    var box = document.getElementById('filter');
    if (box) {
      box.addEventListener('input', function () { var s = state(); s.filter = box.value; writeState(s); apply(s); });
    }
    window.addEventListener('hashchange', function () { apply(state()); });
    apply(state());
    document.body.setAttribute('data-ready', '1');
  });
})();
"""


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _float(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f


def _g(v: Any, digits: int = 4) -> str:
    f = _float(v)
    if f is None:
        return "-"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    return f"{f:.{digits}g}"


def _page(title: str, body: str, *, script: bool = False) -> str:
    js = f"<script>{_JS}</script>" if script else ""
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_e(title)}</title><style>{_CSS}</style>{js}</head>\n<body>{body}</body></html>\n")


def _flag_badges(flags: list[str]) -> str:
    if not flags:
        return '<span class="none">-</span>'
    return "".join(f'<span class="flag" title="{_e(FLAGS.get(f, f))}">{_e(FLAG_CODES.get(f, f))} {_e(f)}</span>'
                   for f in flags)


def _radius_html(row: Mapping[str, str]) -> str:
    cap = " (box)" if row.get("at_cap") == "true" else ""
    return (f"<b>{_g(row.get('radius'))}</b>{cap} <span class=\"bracket\">[{_g(row.get('r_lo'))}, "
            f"{_g(row.get('r_hi'))}]</span>")


def _return_html(row: Mapping[str, str]) -> str:
    m, s = _float(row.get("mean_return")), _float(row.get("std_return"))
    if m is None:
        return '<span class="none">-</span>'
    return f"{m:.1f}" + (f" ± {s:.1f}" if s is not None else "")


def _find(ref: str, bases: list[Path]) -> Path | None:
    if not ref:
        return None
    p = Path(ref)
    for cand in ([p] if p.is_absolute() else [b / p for b in bases]):
        if cand.is_file():
            return cand
    return None


def write_site(leaderboard: str | os.PathLike, out_dir: str | os.PathLike, *, figures: bool = True,
               title: str | None = None) -> Path:
    """Write the static site of a leaderboard CSV into ``out_dir`` (created; files of an earlier site replaced).

    Args:
        leaderboard: the CSV (read through :class:`~roa_gym.leaderboard.Leaderboard`, so a CSV of another schema is
            refused with its one-line error).
        out_dir: the site's folder; a page of an earlier site there whose row is gone is removed.
        figures: also draw the leaderboard figures (:meth:`Leaderboard.plot`) into ``out_dir/figures``; the ROA
            slices found beside the CSV (``figures/slice-<agent>__<task>.png``) are copied either way.
        title: the page title (default: the CSV's file name).

    Returns:
        The path of ``index.html``.

    Raises:
        LeaderboardError: no such CSV, another schema, or no rows.
    """
    src = Path(leaderboard)
    if not src.is_file():
        raise LeaderboardError(f"expected an existing leaderboard CSV, actual value: {str(src)!r} does not exist; "
                               f"pass --leaderboard (the shipped tables: evaluations/leaderboard*.csv)")
    lb = Leaderboard(src)
    rows = lb.rows()
    if not rows:
        raise LeaderboardError(f"expected a leaderboard with at least one row, actual value: {str(src)!r} has none; "
                               f"run `roa-gym leaderboard run SUITE.toml` first")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"expected OUT_DIR to be a folder, actual value: {str(out)!r} is a file; pass "
                                 f"another folder")
    for sub in ("rows", "figures", "scorecards"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    src_dir = src.resolve().parent
    bases = [Path.cwd(), src_dir, src_dir.parent]
    figs: list[tuple[str, str]] = []
    if figures:
        for p in lb.plot(out / "figures"):
            figs.append((f"figures/{p.name}", p.name))
    slices: dict[str, str] = {}  # row key -> its ROA slice's file name
    copied: set[str] = set()
    for r in rows:
        name = f"slice-{file_part(r['agent'])}__{file_part(r['task'])}.png"
        found = _find(f"figures/{name}", [src_dir])
        if found is None:
            continue
        if name not in copied:
            copied.add(name)
            shutil.copyfile(found, out / "figures" / name)
            figs.append((f"figures/{name}", f"ROA slice: {r['agent']} on {r['task']}"))
        slices[r["key"]] = name
    cards: dict[str, str] = {}
    for r in rows:
        card = _find(r.get("scorecard", ""), bases)
        if card is not None:
            shutil.copyfile(card, out / "scorecards" / card.name)
            cards[r["key"]] = card.name
    keys = {r["key"] for r in rows}
    for old in (out / "rows").glob("*.html"):  # an earlier site's pages of rows no longer on the board
        if re.fullmatch(r"[0-9a-f]{16}", old.stem) and old.stem not in keys:
            old.unlink()
    for r in rows:
        (out / "rows" / f"{r['key']}.html").write_text(_row_page(r, cards.get(r["key"]), slices.get(r["key"])),
                                                       encoding="utf-8")
    index = out / "index.html"
    index.write_text(_index(rows, src, cards, figs, title or src.name), encoding="utf-8")
    return index


def _flags(row: Mapping[str, str]) -> list[str]:
    return [f for f in str(row.get("flags", "")).split(";") if f]


def _index(rows: list[dict[str, str]], src: Path, cards: dict[str, str], figs: list[tuple[str, str]],
           title: str) -> str:
    tasks: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        tasks.setdefault(r["task"], []).append(r)
    cols = "".join(f'<col style="width:{w}%">' for w in _WIDTHS)
    head = "".join(
        f'<th data-key="{k}" data-type="{t}"' + (' class="sortable" title="click to sort"' if t != "none" else "")
        + f">{_e(h)}</th>" for k, h, t in COLUMNS)
    sections = []
    for task, trs in tasks.items():
        env = trs[0].get("env", "")
        r_max = _g(trs[0].get("r_max"))
        body = "".join(_index_row(r, cards.get(r["key"])) for r in trs)
        sections.append(
            f'<section><h2 id="task-{_e(file_part(task))}">{_e(task)} <small>{_e(env)} · {len(trs)} row(s) · radius in '
            f'the task\'s C-metric (r_max = {r_max}; "(box)": no counterexample in the whole admissible box)</small>'
            f'</h2><table class="lb" data-task="{_e(task)}"><colgroup>{cols}</colgroup><thead><tr>{head}</tr></thead>'
            f"<tbody>{body}</tbody>"
            f"</table></section>")
    used = {f for r in rows for f in _flags(r)}
    flags = "".join(f'<dt id="flag-{_e(f)}">{_e(FLAG_CODES.get(f, ""))} {_e(f)}'
                    + (" <small>(on this board)</small>" if f in used else "") + f"</dt><dd>{_e(FLAGS[f])}</dd>"
                    for f in FLAGS)
    fig_html = "".join(f'<figure><a href="{_e(p)}"><img src="{_e(p)}" alt="{_e(c)}"></a><figcaption>{_e(c)}'
                       f"</figcaption></figure>" for p, c in figs) or '<p class="none">(no figures)</p>'
    versions = sorted({r.get("roa_gym_version", "") for r in rows} - {""})
    body = (
        f"<header><h1>{_e(title)}</h1><p>{len(rows)} rows on {len(tasks)} task(s), from {_e(src.as_posix())}"
        f"{' · roa_gym ' + _e(', '.join(versions)) if versions else ''}. Radius: the largest r with no failing x0 "
        f"found by the attack in {{x : ||C (x − x_e)||_p ≤ r}}; an estimate, not a certificate; [r_lo, r_hi] "
        f"brackets it.</p></header><main>"
        f'<div class="toolbar"><input id="filter" type="search" placeholder="filter: agent, task, flag, criterion …" '
        f'aria-label="filter rows"><span id="shown">{len(rows)} of {len(rows)} rows</span><span>click a column '
        f"header to sort</span></div>"
        + "".join(sections)
        + f'<h2 id="flags">Flags</h2><p>Reliability flags an estimate may carry (roa_gym.search.FLAGS); hover a flag '
          f'in the tables for its meaning.</p><dl class="flags">{flags}</dl>'
        + f'<h2 id="figures">Figures</h2>{fig_html}</main>'
    )
    return _page(title, body, script=True)


def _index_row(r: Mapping[str, str], card: str | None) -> str:
    crit = criterion_of_settings(r.get("settings", ""))
    m = _float(r.get("mean_return"))
    link = f'<a href="rows/{_e(r["key"])}.html">row</a> · ' + (
        f'<a href="scorecards/{_e(card)}">JSON</a>' if card else '<span class="none">no scorecard</span>')
    cells = [
        ("agent", _e(r["agent"]), None), ("algo", _e(r.get("algo", "")), None), ("norm", "l" + _e(r["norm"]), None),
        ("T", _e(r["T"]), r["T"]), ("delta", _e(_g(r["delta"])), r["delta"]), ("criterion", _e(crit), None),
        ("radius", _radius_html(r), r["radius"]), ("return", _return_html(r), "" if m is None else repr(m)),
        ("flags", _flag_badges(_flags(r)), ";".join(_flags(r))), ("links", link, None),
    ]
    tds = "".join(f'<td class="{"num" if k in _NUM_COLUMNS else k}"'
                  + (f' data-v="{_e(v)}"' if v is not None else "") + f">{h}</td>" for k, h, v in cells)
    return f'<tr data-key="{_e(r["key"])}">{tds}</tr>'


def _row_page(r: Mapping[str, str], card: str | None, slice_png: str | None) -> str:
    title = f"{r['agent']} on {r['task']} (l{r['norm']}, T={r['T']}, δ={_g(r['delta'])})"
    kv = "".join(f"<tr><td>{_e(k)}</td><td>{_e(v) if v != '' else '<span class=none>-</span>'}</td></tr>"
                 for k, v in r.items())
    flags = _flags(r)
    expl = ("".join(f"<dt>{_e(FLAG_CODES.get(f, ''))} {_e(f)}</dt><dd>{_e(FLAGS.get(f, ''))}</dd>" for f in flags)
            if flags else "<dd class=\"none\">none: a clean estimate</dd>")
    card_html = (f'<p>Scorecard: <a href="../scorecards/{_e(card)}">{_e(card)}</a> (the full evaluation: provenance, '
                 f"every level of the search, the counterexample, the check).</p>" if card else
                 f"<p class=\"none\">No scorecard found for this row ({_e(r.get('scorecard', '') or 'none recorded')})."
                 f"</p>")
    fig = (f'<figure><img src="../figures/{_e(slice_png)}" alt="ROA slice"><figcaption>ROA slice of {_e(r["agent"])} '
           f"on {_e(r['task'])}</figcaption></figure>" if slice_png else "")
    data = json.dumps(dict(r)).replace("</", "<\\/")
    body = (f"<header><h1>{_e(title)}</h1><p><a href=\"../index.html\" style=\"color:#fff\">← the leaderboard</a>"
            f"</p></header><main><h2>Radius</h2><p>{_radius_html(r)} · criterion "
            f"{_e(criterion_of_settings(r.get('settings', '')))} · return {_return_html(r)}</p>{card_html}"
            f'<h2>Flags</h2><dl class="flags">{expl}</dl>{fig}<h2>Every column</h2><table class="kv">{kv}</table>'
            f"<script type=\"application/json\" id=\"row\">{data}</script>"
            f"</main>")
    return _page(title, body)


__all__ = ["COLUMNS", "write_site"]
