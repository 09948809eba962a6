"""Functions the sandbox tests run in child processes (tests/test_untrusted.py).

A light module on purpose: a child imports it by name under its memory cap, so it must not pull in
the test module's imports (FastAPI, httpx, torch).
"""

from __future__ import annotations

import os
import time

import numpy as np

from model.errors import UnsupportedFormat


def points(n: int) -> object:
    """A PointCloud of ``n`` seeded points, intensity 0..n-1."""
    from indexer.io import PointCloud

    rng = np.random.default_rng(0)
    return PointCloud(xyz=rng.normal(size=(n, 3)), intensity=np.arange(n, dtype=np.float32), meta={"n": n})


def invalid() -> None:
    raise UnsupportedFormat("scan.xyz: not a point cloud")


def value_error() -> None:
    raise ValueError("plain bug")


def allocate() -> bytes:
    return np.ones(4 << 30, dtype=np.uint8).tobytes()  # 4 GiB, past any cap the tests use


def sleep() -> None:
    time.sleep(60)


def abort() -> None:
    os.abort()


def rust_oom() -> None:
    os.write(2, b"memory allocation of 28067247680 bytes failed\n")  # what Rust's handle_alloc_error prints
    os.abort()


def pid() -> int:
    return os.getpid()


def ignore_args(fn_name: str, *_: object) -> object:
    """Call this module's ``fn_name`` without arguments (stands in for the parser in service tests)."""
    return globals()[fn_name]()
