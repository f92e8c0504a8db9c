"""Torch's thread count around roa_gym's work: :func:`torch_threads`.

The networks roa_gym rolls out are small (two or three layers of a few hundred units) and are called once per step
on a batch: on a busy 2-core machine two torch threads ran about 10x slower than one (the threads' hand-offs cost
more than the matrix products). The CLI runs with one thread (``--threads``); the Python API's entry points
(:func:`roa_gym.evaluate.evaluate_agent`, :meth:`roa_gym.evaluate.EvaluationPlan.run`,
:class:`roa_gym.callbacks.ROACallback`) take ``threads=1`` too and restore the count after, so a caller's own
torch work (an SB3 training run around the callback) keeps its setting.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

#: Torch threads of an evaluation unless told otherwise (measured: see the module's docstring).
DEFAULT_THREADS = 1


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
    import torch  # deferred: `import roa_gym` stays light
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["DEFAULT_THREADS", "torch_threads"]
