"""What every benchmark script here writes: ``NAME.json`` (meta + results) and ``NAME.md`` side by side.

Imported by the scripts of this folder (run as ``python evaluations/benchmarks/SCRIPT.py``, which puts
this folder on ``sys.path``).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any


def machine_meta(**extra: Any) -> dict[str, Any]:
    """When and where a benchmark ran: time, platform, CPUs, Python, load average at the start."""
    meta = {"created_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.platform(),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_avg_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}
    meta.update(extra)
    return meta


def write_results(out: str | Path, payload: dict[str, Any], md: str) -> str:
    """Write ``out.json`` (the payload) and ``out.md`` (the table); return the markdown.

    ``out`` may be given with or without a suffix; its folder is created.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
    out.with_suffix(".md").write_text(md if md.endswith("\n") else md + "\n")
    return md
