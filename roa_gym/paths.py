"""Where the shipped task files and agent bundles are, in a checkout and in an installed wheel.

The repository keeps them in its top-level folders ``envs/`` (task files) and ``agents/`` (agent
bundles and training recipes). The build ships them inside the package as ``roa_gym/data/envs`` and
``roa_gym/data/agents`` (``[tool.setuptools.package-dir]`` in pyproject.toml; only the bundles the
tasks and the CLI name, not every checkpoint). A regular install finds them there; a checkout and an
editable install find the top-level folders.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import stat
import tempfile
from pathlib import Path

from roa_gym.errors import Error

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


class UnsafePathError(Error, OSError):
    """An output path a whole-file write would damage (a device, a FIFO, a hard-linked file) or cannot reach (a
    symlink loop): refused before anything is written."""


_SPECIAL = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
            (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def replace_problem(mode: int, nlink: int = 1) -> str:
    """Why a file of this ``st_mode`` and link count must not be replaced by a new file renamed over it, as the end
    of a sentence (``"is a character device, not a regular file"``), or ``""`` when it may.

    A rename puts a regular file where a device, FIFO or socket was (as root, over ``/dev/null``), and gives one
    name of a hard-linked file new bytes while its other names keep the old ones. A function of the stat result
    only, so it is testable with any mode (``stat.S_IFCHR | 0o666``) without touching a device.

    Example:
        >>> replace_problem(stat.S_IFCHR | 0o666)
        'is a character device, not a regular file'
        >>> replace_problem(stat.S_IFREG | 0o644), replace_problem(stat.S_IFREG | 0o644, nlink=2)[:15]
        ('', 'has 2 hard link')
    """
    for test, name in _SPECIAL:
        if test(mode):
            return f"is {name}, not a regular file"
    if not stat.S_ISREG(mode):
        return "is not a regular file"
    if nlink > 1:
        others = "the other name" if nlink == 2 else f"the other {nlink - 1} names"
        return (f"has {nlink} hard links (a write renames a new file over this name, so {others} would keep the old "
                f"bytes); write to a copy (cp), or link with ln -s instead")
    return ""


def write_target(path: str | os.PathLike, *, what: str = "output") -> Path:
    """Where a write to ``path`` lands: a symlink's final target (the link stays a link), else the path itself.

    Raises:
        UnsafePathError: a symlink loop (one line naming the path).
    """
    path = Path(path)
    if not path.is_symlink():
        return path
    try:
        os.stat(path)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise UnsafePathError(f"expected the {what} path {str(path)!r} to be a file or a symlink to one, actual "
                                  f"value: a symlink loop ({os.readlink(path)!r}); remove the link or pass another "
                                  f"path") from None
    return Path(os.path.realpath(path))


def check_replaceable(path: str | os.PathLike, *, what: str = "output") -> os.stat_result | None:
    """Refuse, before writing, an existing ``path`` (through symlinks) that a whole-file write would damage
    (:func:`replace_problem`). Returns the target's stat result, None when it does not exist yet.

    Raises:
        UnsafePathError: one line naming the path and why.
    """
    target = write_target(path, what=what)
    try:
        st = os.stat(target)
    except FileNotFoundError:
        return None
    problem = replace_problem(st.st_mode, st.st_nlink)
    if problem:
        raise UnsafePathError(f"expected the {what} path {str(path)!r} to be a regular file with one name, actual "
                              f"value: it {problem}; pass another path (it was left untouched)")
    return st


def new_file_mode() -> int:
    """The mode a new file gets from ``open()`` under this process's umask (``0o666 & ~umask``)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def replace_text(path: str | os.PathLike, text: str, *, what: str = "output", exclusive: bool = False) -> Path:
    """Write ``text`` as the whole new content of ``path``, so that a reader or a crash sees the old file or the new
    one, never half of one, and a failure leaves nothing behind.

    - through a symlink, to its final target; refused (:func:`check_replaceable`) where the target is a device,
      FIFO, socket or folder, or has other hard links;
    - a temporary file beside the target (its folder made if missing), written, flushed to disk, given the old
      file's mode (a new file: the umask's) and owner where allowed, then renamed over the target; on any
      failure (a full disk, ``ulimit -f``, a signal) the temporary file is removed;
    - ``exclusive``: the new name is linked into place, which fails with FileExistsError if it exists (so of two
      writers to one new path exactly one succeeds).

    Returns:
        The path written (the target, for a symlink).
    """
    path = Path(path)
    target = path if exclusive else write_target(path, what=what)
    st = None if exclusive else check_replaceable(path, what=what)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = new_file_mode() if st is None else stat.S_IMODE(st.st_mode)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=str(target.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)  # mkstemp makes 0600
        if st is not None and hasattr(os, "chown"):
            try:
                os.chown(tmp, st.st_uid, st.st_gid)
            except PermissionError:
                pass  # only root may give a file away; the writer then owns the new version
        if exclusive:
            _link_new(tmp, target)
        else:
            os.replace(tmp, target)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
    return target


def _link_new(tmp: str, target: Path) -> None:
    """Put ``tmp`` at the new name ``target``, failing if it exists (a hard link; a filesystem without them: a
    rename after an exclusive create of the name)."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise
    except OSError:
        os.close(os.open(target, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        os.replace(tmp, target)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write a text file whole or not at all (:func:`replace_text`: through symlinks, refusing devices and FIFOs,
    nothing left behind on failure)."""
    replace_text(path, text)
    return Path(path)


def lock_holder(lock: str | os.PathLike) -> str:
    """Who holds a lock file: ``"pid 123 (python -m roa_gym.cli ...)"`` from the kernel's lock table
    (``/proc/locks``, Linux), or ``"another process"`` where that cannot be told."""
    try:
        ino = os.stat(lock).st_ino
        with open("/proc/locks", encoding="utf-8") as f:
            table = f.read().splitlines()
    except OSError:
        return "another process"
    for line in table:
        parts = line.split()
        if len(parts) >= 6 and not line.lstrip().split(":", 1)[1].lstrip().startswith("->"):
            dev_ino = parts[5].split(":")
            if len(dev_ino) == 3 and dev_ino[2] == str(ino) and parts[4].isdigit():
                return f"pid {parts[4]}" + _command_of(parts[4])
    return "another process"


def _command_of(pid: str) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""
    return f" ({cmd[:80]}{'...' if len(cmd) > 80 else ''})" if cmd else ""


def file_part(s: str, empty: str = "x") -> str:
    """``s`` as a part of a file name: each run of characters other than letters, digits, ``.``, ``_`` and ``-``
    becomes one ``-`` (``empty`` where nothing is left). The suites', the CLI's and the leaderboard site's file
    names all use it, so the same agent and task give the same name everywhere.

    >>> file_part("rl-zoo/sac Pendulum-v1")
    'rl-zoo-sac-Pendulum-v1'
    """
    return re.sub(r"[^A-Za-z0-9._-]+", "-", s).strip("-") or empty
