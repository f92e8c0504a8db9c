"""Where the shipped task files and agent bundles are, in a checkout and in an installed wheel.

The repository keeps them in its top-level folders ``envs/`` (task files) and ``agents/`` (agent
bundles and training recipes). The build ships them inside the package as ``roa_gym/data/envs`` and
``roa_gym/data/agents`` (``[tool.setuptools.package-dir]`` in pyproject.toml; only the bundles the
tasks and the CLI name, not every checkpoint). A regular install finds them there; a checkout and an
editable install find the top-level folders.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
SHIPPED = ("envs", "agents")


def checkout_root() -> Path | None:
    """The repository this package runs from (a checkout or an editable install), or None when installed."""
    root = PACKAGE_DIR.parent
    return root if (root / "pyproject.toml").is_file() and (root / "envs").is_dir() else None


def shipped_dir(name: str) -> Path:
    """The shipped ``"envs"`` or ``"agents"`` folder: the package's copy if installed, else the checkout's.

    The path may not exist (a checkout without the folder); callers check.
    """
    if name not in SHIPPED:
        raise ValueError(f"expected one of {SHIPPED}, actual value: {name!r}")
    packaged = PACKAGE_DIR / "data" / name
    if packaged.is_dir():
        return packaged
    root = checkout_root()
    return root / name if root is not None else packaged


def file_sha256(path: str | os.PathLike | None) -> str:
    """SHA-256 hex digest of a file's bytes, ``""`` for None."""
    if path is None:
        return ""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write a text file whole or not at all: a temporary file beside it (its folder made if missing), then
    renamed over it, so a reader or a crash sees the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
