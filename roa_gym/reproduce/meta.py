"""Where and when a reproduction ran: the machine, the package versions, torch threads and the checkout's git state."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from typing import Any

from roa_gym.paths import checkout_root
from roa_gym.scorecard import package_versions


def machine_meta() -> dict[str, Any]:
    """When and where the run happened (the fields of evaluations/benchmarks/_results.py's machine_meta), with
    the package versions, torch threads and the checkout's commit.

    Returns:
        ``created_at``, ``machine``, ``cpus``, ``python``, ``load_avg_start``, ``versions``, ``torch_threads``,
        ``commit`` and ``uncommitted`` (the changed files under roa_gym/).
    """
    meta: dict[str, Any] = {"created_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.platform(),
                            "cpus": os.cpu_count(), "python": platform.python_version(),
                            "load_avg_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
                            "versions": package_versions()}
    try:
        import torch

        meta["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        pass
    meta.update(_git_state())
    return meta


def _git_state() -> dict[str, Any]:
    root = checkout_root()
    if root is None:
        return {"commit": None, "uncommitted": []}
    try:
        def git(*a: str) -> str:
            return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True, check=True,
                                  timeout=20).stdout

        return {"commit": git("rev-parse", "--short", "HEAD").strip(),
                "uncommitted": [ln[3:] for ln in git("status", "--porcelain", "--", "roa_gym").splitlines() if ln]}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "uncommitted": []}


__all__ = ["machine_meta"]
