"""Torch's thread count around roa_gym's work: :func:`torch_threads`.

The networks roa_gym rolls out are small (two or three layers of a few hundred units) and are called once per step
on a batch: on a busy 2-core machine two torch threads ran about 10x slower than one (the threads' hand-offs cost
more than the matrix products). The CLI runs with one thread (``--threads``); the Python API's entry points
(:func:`roa_gym.evaluate.evaluate_agent`, :meth:`roa_gym.evaluate.EvaluationPlan.run`,
:class:`roa_gym.callbacks.ROACallback`) take ``threads=1`` too and restore the count after, so a caller's own
torch work (an SB3 training run around the callback) keeps its setting.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

#: Torch threads of an evaluation unless told otherwise (measured: see the module's docstring).
DEFAULT_THREADS = 1


def cap_threads(n: int, *, what: str = "threads") -> tuple[int, str]:
    """``n`` torch threads capped at this machine's CPU cores, and the warning to show when it was capped ("" if
    not). Torch and OpenBLAS start a thread each: 100000 used up the process limit and crashed, 5000 crawled.

    Example:
        >>> cap_threads(1)
        (1, '')
    """
    cores = os.cpu_count() or 1
    if n <= cores:
        return n, ""
    return cores, (f"{what} {n} is more than the {cores} CPU cores here; using {cores} (more threads than cores only "
                   f"wait on each other)")


@contextmanager
def torch_threads(n: int | None = DEFAULT_THREADS) -> Iterator[None]:
    """Run the block with ``n`` torch threads, restoring the count after; None leaves it as it is.

    Example:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> with torch_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    if n is None:
        yield
        return
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"expected threads an int >= 1 or None, actual value: {n!r}")
    n, warning = cap_threads(n)
    if warning:
        import logging

        logging.getLogger(__name__).warning(warning)
    import torch  # deferred: `import roa_gym` stays light
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["DEFAULT_THREADS", "cap_threads", "torch_threads"]
