"""Paste the generated results tables into README.md (between <!-- BEGIN name --> / <!-- END name --> markers).

Each table is produced by its own command (named in the README above the table); this script only
copies the current results files in, so the README never holds a number no command produced.

    python evaluations/update_readme.py
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "evaluations" / "results"


def _tables(md: str) -> str:
    """The markdown tables and bullet lines of a results file, without its title."""
    lines = md.strip().splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join(lines).strip()


def paper_summary(md: str, payload: dict | None = None) -> str:
    """paper.md's header and one-row-per-experiment table (its per-experiment sections stay in the file), the
    links made relative to the README, and each experiment's figures."""
    head = md.split("\n## ", 1)[0]
    body = _tables(head).replace("](../", "](evaluations/")
    figs = []
    for name, row in ((payload or {}).get("rows") or {}).items():
        for f in row.get("figures") or []:
            rel = "evaluations/" + f.removeprefix("../")
            if (ROOT / rel).is_file():
                figs.append(f"![{name}]({rel})")
    return body + ("\n\n" + "\n".join(figs) if figs else "")


def sections() -> dict[str, str]:
    out: dict[str, str] = {}
    for name, fname in (("cubic", "cubic_scaling.md"), ("agents", "agents.md"), ("rollout", "rollout_batching.md"),
                        ("render", "render_cost.md"), ("callback", "callback_warm_start.md"),
                        ("quality", "estimate_quality.md"), ("suite_ray", "suite_ray.md"), ("criteria", "criteria.md"),
                        ("rollout_backends", "rollout_backends.md"), ("scaling_model", "scaling_model.md"),
                        ("search_speed", "search_speed.md"), ("pixel_agent_wall", "pixel_agent_wall.md")):
        p = RESULTS / fname
        out[name] = _tables(p.read_text()) if p.exists() else f"(not generated yet: `{fname}` is missing)"
    pm, pj = RESULTS / "paper.md", RESULTS / "paper.json"
    out["paper"] = (paper_summary(pm.read_text(), json.loads(pj.read_text()) if pj.exists() else None)
                    if pm.exists() else "(not generated yet: run `roa-gym reproduce`)")
    lb = subprocess.run([sys.executable, str(ROOT / "evaluations" / "make_readme_tables.py")], capture_output=True,
                        text=True, cwd=ROOT)
    out["leaderboard"] = lb.stdout.strip() if lb.returncode == 0 else "(leaderboard not generated yet)"
    from roa_gym.leaderboard import Leaderboard
    from roa_gym.report import render_table

    zm = ROOT / "evaluations" / "leaderboard-zoo-and-mujoco.csv"
    out["zoo_mujoco"] = (render_table(Leaderboard(zm), markdown=True) if zm.exists()
                         else "(not generated yet: run the zoo-and-mujoco suite)")
    return out


def main() -> None:
    readme = ROOT / "README.md"
    text = readme.read_text()
    for name, body in sections().items():
        pat = re.compile(rf"(<!-- BEGIN {name} -->\n).*?(<!-- END {name} -->)", re.S)
        if not pat.search(text):
            raise SystemExit(f"README.md has no <!-- BEGIN {name} --> ... <!-- END {name} --> markers")
        text = pat.sub(lambda m, body=body: m.group(1) + body + "\n" + m.group(2), text)
    readme.write_text(text)
    print("README.md tables updated")


if __name__ == "__main__":
    main()
