"""MkDocs hooks (mkdocs.yml ``hooks:``): the site's home page is the README, and the figures stay where the
benchmarks write them.

- ``index.md`` is generated from ``README.md``: its links into ``docs/`` are made relative to the site; a link to
  any other file of the repository (which the site does not hold) becomes its path in code.
- ``evaluations/figures/`` is served at ``figures/``, so a results page links ``../figures/...`` as the results
  files under ``evaluations/results/`` do, and nothing is copied into ``docs/``.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "evaluations" / "figures"
_LINK = re.compile(r"(?<!!)\[([^\]]+)\]\(([^)\s]+)\)")


def _home(readme: str) -> str:
    def link(m: re.Match) -> str:
        text, target = m.group(1), m.group(2)
        if re.match(r"[a-z]+://|#", target):
            return m.group(0)
        if target.startswith("docs/"):
            return f"[{text}]({target.removeprefix('docs/')})"
        if text.strip("`") == target or text.startswith("`"):
            return f"`{target}`" if text.strip("`") == target else text
        return f"{text} (`{target}`)"

    return _LINK.sub(link, readme)


def on_files(files, config):
    """Add the home page and the figures to the site's files."""
    files.append(File.generated(config, "index.md", content=_home((ROOT / "README.md").read_text())))
    for path in sorted(FIGURES.rglob("*")):
        if path.is_file() and path.suffix.lower() in (".png", ".gif", ".svg", ".jpg", ".mp4"):
            rel = path.relative_to(FIGURES).as_posix()
            files.append(File.generated(config, f"figures/{rel}", abs_src_path=str(path)))
    return files
