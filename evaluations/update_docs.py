"""Paste the generated results into the docs site's results pages (docs/results/*.md), between
``<!-- BEGIN name -->`` / ``<!-- END name -->`` markers.

Each block is produced by its own command (named at the top of its page and above its block); this script only
copies the current results files in, so no page holds a number no command produced. Inside a block the
results file's title is dropped and its headings are moved below the page's own (H3 or lower), so a block never
opens a section of the page.

    python evaluations/update_docs.py           # rewrite the pages
    python evaluations/update_docs.py --check   # exit 1, naming them, where a page is not up to date
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from make_leaderboard_tables import leaderboard_tables

from roa_gym.leaderboard import Leaderboard
from roa_gym.report import render_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "evaluations" / "results"
DOCS = ROOT / "docs" / "results"

#: block name -> the results file it copies (evaluations/results/)
FILES = {
    "quality": "estimate_quality.md", "thin_arc": "estimate_quality_thin_arc.md",
    "cubic": "cubic_scaling.md", "search_speed": "search_speed.md",
    "criteria": "criteria.md", "agents": "agents.md", "rollout": "rollout_batching.md", "render": "render_cost.md",
    "render_batching": "render_batching.md", "seed_spread": "seed_spread.md",
    "callback": "callback_warm_start.md", "suite_ray": "suite_ray.md", "rollout_backends": "rollout_backends.md",
    "step_floor": "step_floor.md", "pixel_agent_wall": "pixel_agent_wall.md", "scaling_model": "scaling_model.md",
    "reliability": "reliability.md", "frame_resolution": "frame_resolution.md",
    "read_error_budget": "read_error_budget.md", "pixel_step": "pixel_step.md",
    "frame_reader_loop": "frame_reader_loop.md",
}
#: page (docs/results/) -> the blocks it holds
PAGES = {
    "paper.md": ["paper"],
    "estimate-quality.md": ["quality", "thin_arc", "cubic", "search_speed"],
    "leaderboards.md": ["leaderboard", "zoo_mujoco", "criteria", "seed_spread"],
    "agents.md": ["agents", "frame_resolution", "read_error_budget", "frame_reader_loop"],
    "performance.md": ["rollout", "step_floor", "render", "render_batching", "pixel_step", "callback", "suite_ray",
                       "rollout_backends", "pixel_agent_wall", "scaling_model"],
    "reliability.md": ["reliability"],
}
#: the highest heading level a block may hold (the pages' sections are H2)
TOP = 3
#: words in a results file that a page says otherwise: a past state of the code where it means the stored
#: baseline, and the README where the manual's long form (the user guide) now holds what they point to
_REWORD = [
    (re.compile(r"against main at [0-9a-f]{7,40}"), "against the stored baseline"),
    (re.compile(r"the README's (flags table|design notes)"), r"the user guide's \1"),
    (re.compile(r"reliability flags \(README\)"), "reliability flags (user guide)"),
]


def block(md: str) -> str:
    """A results file as a page's block: without its title, headings moved to H3 or below."""
    lines = md.strip().splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    levels = [len(m.group(1)) for line in lines if (m := re.match(r"(#+) ", line))]
    shift = max(0, TOP - min(levels)) if levels else 0
    out = []
    fence = False
    for line in lines:
        if line.startswith("```"):
            fence = not fence
        if not fence and re.match(r"#+ ", line):
            line = "#" * shift + line
        for pat, words in _REWORD:
            line = pat.sub(words, line)
        out.append(line)
    return "\n".join(out).strip()


def paper_block(md: str, payload: dict | None) -> str:
    """paper.md as a block: its header, the one-row-per-experiment table and each experiment's section (figures
    linked as the site serves evaluations/figures/: ../figures/ from docs/results/, as from evaluations/results/)."""
    body = block(md)
    shown = set(re.findall(r"\]\((\.\./figures/[^)]+)\)", body))
    figs = []
    for name, row in ((payload or {}).get("rows") or {}).items():
        for f in row.get("figures") or []:
            if f not in shown and (RESULTS / f).resolve().is_file():
                figs.append(f"![{name}]({f})")
                shown.add(f)
    return body + ("\n\n" + "\n".join(figs) if figs else "")


def sections() -> dict[str, str]:
    """Every block's text, from the results files as they are."""
    out: dict[str, str] = {}
    for name, fname in FILES.items():
        p = RESULTS / fname
        missing = f"(not generated yet: `evaluations/results/{fname}` is missing)"
        out[name] = block(p.read_text()) if p.exists() else missing
    pm, pj = RESULTS / "paper.md", RESULTS / "paper.json"
    out["paper"] = (paper_block(pm.read_text(), json.loads(pj.read_text()) if pj.exists() else None)
                    if pm.exists() else "(not generated yet: run `roa-gym reproduce`)")
    lb = ROOT / "evaluations" / "leaderboard.csv"
    out["leaderboard"] = block(leaderboard_tables(lb)) if lb.exists() else "(not generated yet: run the zoo suite)"
    zm = ROOT / "evaluations" / "leaderboard-zoo-and-mujoco.csv"
    out["zoo_mujoco"] = (block(render_table(Leaderboard(zm), markdown=True)) if zm.exists()
                         else "(not generated yet: run the zoo-and-mujoco suite)")
    return out


def render(page: Path, text: str, blocks: dict[str, str], names: list[str]) -> str:
    """The page with each of its blocks replaced."""
    for name in names:
        pat = re.compile(rf"(<!-- BEGIN {name} -->\n).*?(<!-- END {name} -->)", re.S)
        if not pat.search(text):
            raise SystemExit(f"{page.relative_to(ROOT)} has no <!-- BEGIN {name} --> ... <!-- END {name} --> markers")
        text = pat.sub(lambda m, body=blocks[name]: m.group(1) + body + "\n" + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 where a page is not up to date")
    a = ap.parse_args(argv)
    blocks = sections()
    stale = []
    for fname, names in PAGES.items():
        page = DOCS / fname
        old = page.read_text()
        new = render(page, old, blocks, names)
        if new != old:
            stale.append(str(page.relative_to(ROOT)))
            if not a.check:
                page.write_text(new)
    if a.check:
        print("\n".join(f"not up to date: {p}" for p in stale) or "docs/results: up to date")
        return 1 if stale else 0
    print(f"docs/results: {len(stale)} page(s) updated" + (f" ({', '.join(stale)})" if stale else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
