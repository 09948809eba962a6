"""Process runtime settings for CPU work: one place that sets the thread counts and puts them back.

:func:`threads` is a context manager: ``with threads(n):`` sets torch's intra-op thread count (and, when
FAISS is already imported, FAISS's OpenMP thread count) to ``n`` and restores the previous values on exit,
even on an exception. ``threads(None)`` changes nothing, so callers can pass an optional ``--threads``
straight through.

What it does not do: ``OMP_WAIT_POLICY=PASSIVE`` (the entry points and test files ``setdefault`` it) must be
in the environment before torch / FAISS load their OpenMP runtime, so it cannot be a scoped setting; and
torch's inter-op pool (``torch.set_num_interop_threads``) can be set only once per process, so it is left
alone. Importing this module imports neither torch nor FAISS.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass(frozen=True)
class ThreadCounts:
    """Thread counts in effect: ``torch`` intra-op threads, ``faiss`` OpenMP threads (None: FAISS not imported)."""

    torch: int
    faiss: int | None


def current_threads() -> ThreadCounts:
    """The thread counts now in effect (FAISS's only when it is already imported; this never imports it)."""
    import torch

    faiss = sys.modules.get("faiss")
    return ThreadCounts(torch.get_num_threads(), int(faiss.omp_get_max_threads()) if faiss is not None else None)


def _apply(counts: ThreadCounts) -> None:
    import torch

    if torch.get_num_threads() != counts.torch:
        torch.set_num_threads(counts.torch)
    faiss = sys.modules.get("faiss")
    if faiss is not None and counts.faiss is not None:
        faiss.omp_set_num_threads(counts.faiss)


@contextmanager
def threads(n: int | None) -> Iterator[ThreadCounts]:
    """Run the block with ``n`` CPU threads for torch (intra-op) and FAISS (OpenMP, if imported); restore the
    previous counts on exit. Yields the counts in effect inside the block. ``n=None``: no change (yields the
    current counts). ``n < 1`` raises ``ValueError``. FAISS first imported inside the block is not touched."""
    if n is None:
        yield current_threads()
        return
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"thread count must be a positive integer, got {n!r}")
    before = current_threads()
    inside = ThreadCounts(int(n), int(n) if before.faiss is not None else None)
    _apply(inside)
    try:
        yield inside
    finally:
        _apply(before)
