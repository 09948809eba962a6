"""model.runtime.threads: sets torch's (and FAISS's) CPU thread counts for a block and restores them."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
import torch

from model.runtime import current_threads, threads


def _other(n: int) -> int:
    return 1 if n != 1 else 2


def test_threads_sets_and_restores_torch() -> None:
    before = torch.get_num_threads()
    target = _other(before)
    with threads(target) as inside:
        assert torch.get_num_threads() == target and inside.torch == target
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError, match="boom"), threads(target):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before  # restored on an exception too
    with threads(target), threads(before):  # nested: each level puts back its own
        assert torch.get_num_threads() == before
    assert torch.get_num_threads() == before


def test_threads_sets_and_restores_faiss() -> None:
    faiss = pytest.importorskip("faiss")
    before = faiss.omp_get_max_threads()
    target = _other(before)
    with threads(target) as inside:
        assert faiss.omp_get_max_threads() == target and inside.faiss == target
    assert faiss.omp_get_max_threads() == before and current_threads().faiss == before


def test_threads_none_changes_nothing_and_bad_counts_raise() -> None:
    before = torch.get_num_threads()
    with threads(None) as inside:
        assert inside.torch == before == torch.get_num_threads()
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="positive integer"), threads(bad):  # type: ignore[arg-type]
            pass
    assert torch.get_num_threads() == before
