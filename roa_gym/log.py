"""Logging: the library reports through the ``roa_gym`` logger hierarchy and never prints.

Each module logs to ``logging.getLogger(__name__)`` (``roa_gym.train``, ``roa_gym.callbacks``, ...). Nothing
is shown until someone attaches a handler: an application configures :mod:`logging` as it likes, and the
CLI, ``verbose=1`` training and the verbose :class:`~roa_gym.callbacks.ROACallback` call :func:`enable`, which
attaches one message-only handler on stdout (the way SB3's ``verbose=1`` prints). While tqdm progress bars
run, :func:`progress_safe` routes the lines through ``tqdm.write`` (``tqdm.contrib.logging``) so bars and
lines don't overwrite each other.
"""

from __future__ import annotations

import contextlib
import logging
import sys

#: The root of the library's loggers.
ROOT = "roa_gym"


class _StdoutHandler(logging.StreamHandler):
    """A handler on whatever ``sys.stdout`` is at each record (pytest and notebooks swap it)."""

    def __init__(self) -> None:
        super().__init__(sys.stdout)

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stdout
        super().emit(record)


def enable(level: int = logging.INFO) -> logging.Logger:
    """Show the library's records of ``level`` and above on stdout, as bare messages.

    Idempotent: a second call adds no second handler. The ``roa_gym`` logger then stops propagating, so an
    application's root handler doesn't print each line twice. An application that configured ``roa_gym``'s
    logger itself (a handler of its own) is left as it is.
    """
    logger = logging.getLogger(ROOT)
    ours = [h for h in logger.handlers if isinstance(h, _StdoutHandler)]
    if logger.handlers and not ours:
        return logger
    if not ours:
        handler = _StdoutHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    if logger.level == logging.NOTSET or logger.level > level:
        logger.setLevel(level)
    return logger


@contextlib.contextmanager
def progress_safe(active: bool = True):
    """Within: the library's log lines go through ``tqdm.write`` (when ``active``), so progress bars survive."""
    if not active:
        yield
        return
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm(loggers=[logging.getLogger(ROOT)]):
        yield
