"""Run untrusted-input decoding in child processes with a memory cap and a wall-clock budget.

A decoder fed a hostile file can loop, allocate without bound or abort the whole process (a Rust
``handle_alloc_error`` in lazrs is a SIGABRT no ``except`` can catch). :func:`run_sandboxed` and
:class:`SandboxPool` run a *module-level* function in a child process whose address space is capped
with ``RLIMIT_AS`` (``memory_mb``) and which is killed after ``timeout_s`` seconds of wall-clock time.

Contract of ``run(fn, *args)``
    * returns ``fn(*args)`` (picklable);
    * :class:`model.errors.InvalidPointCloud` (and subclasses) raised by ``fn`` are raised again in the
      caller with the same type and message; any other exception is raised again as itself when it
      pickles, else as ``RuntimeError`` with its text;
    * :class:`SandboxLimit` with ``kind`` ``"memory"`` (MemoryError in the child, or the child aborted
      after an allocation failure), ``"timeout"`` (the child overran and was killed) or ``"crash"``
      (the child died from a signal or exited, e.g. a Rust abort or a segfault).

Transport: work and results travel over a Unix socketpair between our own processes (never network
data); both are pickled with protocol 5 and their large contiguous buffers (numpy arrays, ``bytes``
arguments of 64 KiB or more) are sent out of band, raw, into pre-sized ``bytearray`` s (writable
arrays): about 1 ms for a 1.2 MB upload in and a 100k-point cloud out.
Children start from a ``forkserver`` (never a plain fork of a threaded server),
which preloads :mod:`indexer.io` so a new worker is ready in tens of milliseconds. A child's stderr
goes to a small per-worker file, truncated before each job and read when the child dies, to tell an
allocation abort ("memory allocation of N bytes failed") from another crash. Children write no core
files (``RLIMIT_CORE`` 0).
"""

from __future__ import annotations

import io
import logging
import multiprocessing as mp
import os
import pickle
import queue
import resource
import signal
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from multiprocessing import forkserver, popen_forkserver, reduction, spawn, util
from multiprocessing.connection import wait
from multiprocessing.context import set_spawning_popen
from pathlib import Path
from typing import Any, TypeVar

from model.errors import InvalidPointCloud

__all__ = ["SandboxLimit", "SandboxPool", "run_sandboxed"]

log = logging.getLogger("agloc.sandbox")
T = TypeVar("T")

KINDS: tuple[str, ...] = ("memory", "timeout", "crash")
_PRELOAD = ["indexer.io"]
_ALLOC_FAILURE_MARKERS = ("memory allocation of", "MemoryError", "std::bad_alloc", "out of memory")
_STDERR_READ = 65536


class SandboxLimit(Exception):
    """The sandboxed call hit a limit; ``kind`` is "memory", "timeout" or "crash"; the message is for a user."""

    def __init__(self, kind: str, message: str) -> None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        super().__init__(message)
        self.kind = kind

    def __reduce__(self) -> tuple[Any, ...]:
        return (SandboxLimit, (self.kind, str(self)))


# ----------------------------------------------------------------------------------------------------
# wire format (between our own processes only): frames on a Unix socketpair
#   "<QI" (head length, buffer count), "<Q" per buffer length, the pickled head, each buffer raw.
# A socketpair moves a 3 MB cloud in ~0.5 ms where a multiprocessing Pipe (64 KiB chunks) takes 4-8 ms.

_FRAME = struct.Struct("<QI")
_LEN = struct.Struct("<Q")
_OUT_OF_BAND_MIN = 1 << 16  # bytes arguments at least this large travel raw, out of the pickle


def _send(sock: socket.socket, obj: Any) -> None:
    """Pickle ``obj`` (protocol 5); contiguous buffers (numpy arrays, large bytes) go out of band, raw."""
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sock.sendall(_FRAME.pack(len(head), len(raws)) + b"".join(_LEN.pack(r.nbytes) for r in raws))
    sock.sendall(head)
    for r in raws:
        sock.sendall(r)


def _recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            raise EOFError("sandbox peer closed the connection")
        got += k
    return buf


def _recv(sock: socket.socket, max_bytes: int | None = None) -> Any:
    """Receive what :func:`_send` sent; out-of-band buffers land in writable bytearrays.

    ``max_bytes``: refuse (EOFError) a frame announcing more in all, before allocating it.
    """
    head_len, n_bufs = _FRAME.unpack(_recv_exact(sock, _FRAME.size))
    if max_bytes is not None and (head_len > max_bytes or n_bufs > max_bytes // 8):
        raise EOFError(f"sandbox peer announced a {head_len}-byte frame of {n_bufs} buffers")
    sizes = struct.unpack(f"<{n_bufs}Q", _recv_exact(sock, 8 * n_bufs)) if n_bufs else ()
    if max_bytes is not None and head_len + sum(sizes) > max_bytes:
        raise EOFError(f"sandbox peer announced {head_len + sum(sizes)} bytes, more than {max_bytes}")
    head = _recv_exact(sock, head_len)
    return pickle.loads(head, buffers=[_recv_exact(sock, n) for n in sizes])


def _out_of_band(args: tuple[Any, ...]) -> tuple[Any, ...]:
    return tuple(pickle.PickleBuffer(a) if isinstance(a, bytes) and len(a) >= _OUT_OF_BAND_MIN else a for a in args)


def _in_band(args: tuple[Any, ...]) -> tuple[Any, ...]:
    """Undo :func:`_out_of_band` in the child: large bytes arrive as read-only memoryviews."""
    return tuple(bytes(a) if isinstance(a, memoryview) else a for a in args)


# ----------------------------------------------------------------------------------------------------
# child side


def _set_memory_cap(memory_mb: int) -> None:
    limit = int(memory_mb) * 1024 * 1024
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # an abort must not write a core of up to the cap


def _redirect_stderr(path: str) -> None:
    """Send fd 2 to ``path`` and unlink it: the parent reads through its own descriptor, and nothing
    is left on disk however either process ends."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        os.unlink(path)
    except OSError:
        pass


def _reset_stderr() -> None:
    try:
        os.ftruncate(2, 0)
        os.lseek(2, 0, os.SEEK_SET)
    except OSError:
        pass


def _encode_error(exc: BaseException) -> tuple[str, Any]:
    if isinstance(exc, MemoryError):
        return "memory", str(exc)
    if isinstance(exc, InvalidPointCloud):
        return "invalid", (type(exc), str(exc))
    try:
        blob = pickle.dumps(exc)
        pickle.loads(blob)
        return "error", exc
    except Exception:  # noqa: BLE001 - an exception that does not pickle is sent as text
        return "error", RuntimeError(f"{type(exc).__name__}: {exc}")


def _worker_main(sock: socket.socket, memory_mb: int, stderr_path: str) -> None:
    """Child loop: receive (fn, args), run, send ("ok", result) or an error; exit on EOF or None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _redirect_stderr(stderr_path)
    _set_memory_cap(memory_mb)
    while True:
        try:
            job = _recv(sock)
        except (EOFError, OSError):
            return
        except BaseException as exc:  # noqa: BLE001 - an unpicklable job (import error, memory) is reported
            _send(sock, _encode_error(exc))
            return  # the stream may be out of step: this worker is done
        if job is None:
            return
        fn, args = job
        del job
        _reset_stderr()
        try:
            result = fn(*_in_band(args))
        except BaseException as exc:  # noqa: BLE001 - every failure is reported to the parent
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
            reply = _encode_error(exc)
            del exc
            _send(sock, reply)
            continue
        del args
        try:
            _send(sock, ("ok", result))
        except MemoryError:
            _send(sock, ("memory", "result too large to send"))
        del result


# ----------------------------------------------------------------------------------------------------
# parent side


def _context() -> Any:
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


class _NoMainPopen(popen_forkserver.Popen):
    """forkserver Popen that does not re-run the parent's ``__main__`` in the child.

    The stdlib re-imports the parent's main script (pytest, a bench script, ``<stdin>``) in every
    child; our workers only need importable module-level functions, so the main entries are dropped
    from the preparation data (less start time and less address space under the cap).
    """

    def _launch(self, process_obj: Any) -> None:
        prep_data = spawn.get_preparation_data(process_obj._name)  # noqa: SLF001 - as the stdlib does
        prep_data.pop("init_main_from_path", None)
        prep_data.pop("init_main_from_name", None)
        buf = io.BytesIO()
        set_spawning_popen(self)
        try:
            reduction.dump(prep_data, buf)
            reduction.dump(process_obj, buf)
        finally:
            set_spawning_popen(None)
        self.sentinel, w = forkserver.connect_to_new_process(self._fds)
        _parent_w = os.dup(w)
        self.finalizer = util.Finalize(self, util.close_fds, (_parent_w, self.sentinel))
        with open(w, "wb", closefd=True) as f:
            f.write(buf.getbuffer())
        self.pid = forkserver.read_signed(self.sentinel)


class _Process(mp.get_context("forkserver").Process):  # type: ignore[misc]
    """A forkserver process started with :class:`_NoMainPopen`."""

    @staticmethod
    def _Popen(process_obj: Any) -> Any:  # noqa: N802 - the stdlib's name
        return _NoMainPopen(process_obj)


class _Worker:
    """One child process and the parent's end of its pipe."""

    def __init__(self, memory_mb: int) -> None:
        self.stderr_fd, self.stderr_path = tempfile.mkstemp(prefix="agloc-sandbox-", suffix=".stderr")
        self.sock, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.proc = _Process(target=_worker_main, args=(child, memory_mb, self.stderr_path), daemon=True)
        self.proc.start()
        child.close()
        self.jobs = 0

    def alive(self) -> bool:
        return self.proc.is_alive()

    def stderr_text(self) -> str:
        """What the child wrote to stderr during its last job (the first 64 KiB)."""
        try:
            return os.pread(self.stderr_fd, _STDERR_READ, 0).decode("utf-8", "replace")
        except OSError:
            return ""

    def kill(self) -> None:
        """Kill the child (if alive), reap it and release its stderr file."""
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.sock.close()
        if self.stderr_fd >= 0:
            os.close(self.stderr_fd)
            self.stderr_fd = -1
        Path(self.stderr_path).unlink(missing_ok=True)  # a child that died before it opened the file

    def stop(self) -> None:
        """Ask the child to exit; kill it if it does not within a second."""
        try:
            _send(self.sock, None)
        except (OSError, ValueError):
            pass
        self.proc.join(timeout=1)
        self.kill()


def _died_limit(worker: _Worker, memory_mb: int) -> SandboxLimit:
    code = worker.proc.exitcode
    text = worker.stderr_text()
    if any(m in text for m in _ALLOC_FAILURE_MARKERS):
        return SandboxLimit("memory", f"decoding needed more memory than the limit of {memory_mb} MB")
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        if -code == signal.SIGKILL:
            return SandboxLimit("memory", f"the decoder was killed ({name}), probably for exceeding {memory_mb} MB")
        return SandboxLimit("crash", f"the decoder crashed on this input ({name}); the file is corrupt or hostile")
    return SandboxLimit("crash", f"the decoder exited unexpectedly (exit code {code}); the file is corrupt")


def _raise_error(tag: str, payload: Any, memory_mb: int) -> None:
    if tag == "memory":
        raise SandboxLimit("memory", f"decoding needed more memory than the limit of {memory_mb} MB")
    if tag == "invalid":
        cls, message = payload
        if isinstance(cls, type) and issubclass(cls, InvalidPointCloud):
            raise cls(message)
        raise InvalidPointCloud(message)
    if isinstance(payload, BaseException):
        raise payload
    raise RuntimeError(str(payload))


def _call(worker: _Worker, fn: Callable[..., T], args: tuple[Any, ...], memory_mb: int, timeout_s: float) -> T:
    """Run one job on ``worker``; on any limit the worker is left dead (the caller replaces it)."""
    worker.jobs += 1
    size = sum(memoryview(a).nbytes for a in args if isinstance(a, (bytes, bytearray, memoryview)))
    if size > (memory_mb << 20) // 2:
        raise SandboxLimit("memory", f"the input ({size / 2**20:.0f} MiB) is too large to decode within {memory_mb} MB")
    try:
        _send(worker.sock, (fn, _out_of_band(args)))
    except (OSError, EOFError):
        worker.kill()
        raise SandboxLimit("crash", "the decoder process was gone before the job started") from None
    ready = wait([worker.sock, worker.proc.sentinel], timeout=timeout_s)
    if worker.sock in ready:
        try:
            tag, payload = _recv(worker.sock, max_bytes=memory_mb << 20)  # no result outgrows the child
        except (EOFError, OSError):
            worker.proc.join(timeout=5)
            limit = _died_limit(worker, memory_mb)
            worker.kill()
            raise limit from None
        if tag == "ok":
            return payload
        if tag == "memory":
            worker.kill()  # a process that ran out of address space is not reused
        _raise_error(tag, payload, memory_mb)
    if not ready:
        worker.kill()
        raise SandboxLimit("timeout", f"decoding took longer than the limit of {timeout_s:g} s")
    worker.proc.join(timeout=5)
    limit = _died_limit(worker, memory_mb)
    worker.kill()
    raise limit


def _check_limits(memory_mb: int, timeout_s: float) -> None:
    if int(memory_mb) < 256:  # a worker maps ~200 MB (numpy, laspy, pyproj) before its first job
        raise ValueError(f"memory_mb must be at least 256, got {memory_mb}")
    if not float(timeout_s) > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")


def run_sandboxed(fn: Callable[..., T], *args: Any, memory_mb: int, timeout_s: float) -> T:
    """``fn(*args)`` in a fresh child with ``RLIMIT_AS = memory_mb`` MiB and ``timeout_s`` s of wall clock.

    ``fn`` must be a module-level function. Raises :class:`SandboxLimit` or what ``fn`` raised.
    """
    _check_limits(memory_mb, timeout_s)
    _context()
    worker = _Worker(memory_mb)
    try:
        return _call(worker, fn, args, memory_mb, timeout_s)
    finally:
        if worker.alive():
            worker.stop()
        else:
            worker.kill()


class SandboxPool:
    """``size`` pre-started sandbox workers; :meth:`run` has the :func:`run_sandboxed` contract.

    A worker that died, overran or ran out of memory is replaced in a background thread; a worker is
    also recycled after ``max_jobs`` jobs (bounds fragmentation growth). Thread-safe: concurrent
    :meth:`run` calls use different workers and wait (at most ``timeout_s`` + start time) for a free one.
    """

    def __init__(self, size: int, *, memory_mb: int, timeout_s: float, max_jobs: int = 1000) -> None:
        if int(size) < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        _check_limits(memory_mb, timeout_s)
        self.size = int(size)
        self.memory_mb = int(memory_mb)
        self.timeout_s = float(timeout_s)
        self.max_jobs = int(max_jobs)
        self.replaced = 0
        _context()  # sets the forkserver's preload before it starts
        self._idle: queue.Queue[_Worker] = queue.Queue()
        self._lock = threading.Lock()
        self._closed = False
        self._all: set[_Worker] = set()
        for _ in range(self.size):
            self._idle.put(self._start())

    def _start(self) -> _Worker:
        with self._lock:
            if self._closed:
                raise RuntimeError("sandbox pool is closed")
            worker = _Worker(self.memory_mb)
            self._all.add(worker)
            return worker

    def _replace_async(self, dead: _Worker) -> None:
        with self._lock:
            self._all.discard(dead)
            self.replaced += 1

        def start() -> None:
            try:
                self._idle.put(self._start())
            except Exception as exc:  # noqa: BLE001 - closed pool, or a failed start: logged
                if not self._closed:
                    log.error("could not start a sandbox worker: %s", exc)

        threading.Thread(target=start, name="agloc-sandbox-start", daemon=True).start()

    def _take(self) -> _Worker:
        deadline = time.monotonic() + self.timeout_s + 30.0
        while True:
            if self._closed:
                raise RuntimeError("sandbox pool is closed")
            try:
                worker = self._idle.get(timeout=max(0.01, min(1.0, deadline - time.monotonic())))
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise SandboxLimit("timeout", "no decoder process became free in time") from None
                continue
            if worker.alive():
                return worker
            worker.kill()
            self._replace_async(worker)

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a pooled worker (limits of the pool); same errors as :func:`run_sandboxed`."""
        worker = self._take()
        healthy = False
        try:
            result = _call(worker, fn, args, self.memory_mb, self.timeout_s)
            healthy = True
            return result
        except Exception:
            healthy = worker.alive()
            raise
        finally:
            if healthy and worker.jobs < self.max_jobs and not self._closed:
                self._idle.put(worker)
            else:
                if worker.alive():
                    worker.stop()
                else:
                    worker.kill()
                if not self._closed:
                    self._replace_async(worker)

    def pids(self) -> list[int]:
        """Process ids of the live workers (for tests and monitoring)."""
        with self._lock:
            return [w.proc.pid for w in self._all if w.proc.pid is not None and w.alive()]

    def close(self) -> None:
        """Stop every worker; further :meth:`run` calls raise RuntimeError."""
        with self._lock:
            self._closed = True
            workers = list(self._all)
            self._all.clear()
        for w in workers:
            w.stop()

    def __enter__(self) -> SandboxPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

