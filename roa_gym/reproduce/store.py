"""The partial-result store: the cases an experiment has finished, one JSON object a line, so that a killed run
resumes (``partial/<experiment>-<mode>.jsonl`` under the output folder; removed once the row is written)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from roa_gym.reproduce.report import _json_default


def _read_partial(path: Path) -> list[dict[str, Any]]:
    """The cases an interrupted run wrote (one JSON object a line); a torn last line is skipped."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def _append_partial(path: Path, case: dict[str, Any]) -> None:
    """Add one case as a line (fsynced); after a torn last line, start a new line so this one stays whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torn = False
    if path.is_file() and path.stat().st_size > 0:
        with open(path, "rb") as f:  # the last byte only: appends stay O(1) as the file grows
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        f.write(("\n" if torn else "") + json.dumps(case, default=_json_default) + "\n")
        f.flush()
        os.fsync(f.fileno())


__all__: list[str] = []
