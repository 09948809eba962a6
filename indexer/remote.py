"""Stores and catalogs in object storage: S3-compatible (``s3://``), GCS, Azure — any URL fsspec opens.

agloc serves and builds stores on local disk (memory maps, SQLite and raster windows need files). A store in
object storage is a copy of a local one, file for file, under a URL prefix (``s3://bucket/stores/city``):

* **Push** (:func:`push`; ``agloc push LOCAL URL``, and ``agloc index ... --out URL``, which builds in a local work
  directory and pushes): the local store is verified first (every size and sha256, :func:`indexer.store.verify_store`);
  the remote ``manifest.json`` is deleted, the files whose size or sha256 differ from what the old remote manifest
  listed are uploaded, then the new ``manifest.json``, then the files only the old manifest listed are removed.
  The manifest is the commit marker: a reader that finds it finds every file it lists, with those checksums; a
  reader during a push finds no store, never a mix of two.
* **Pull** (:func:`pull`; ``agloc pull URL DIR``, and ``agloc serve URL``, which pulls into its cache directory,
  ``AGLOC_CACHE_DIR``): the local ``manifest.json`` is removed first, the remote one read and validated; each file
  it lists that the local copy lacks, or holds with another size or sha256, is downloaded to ``NAME.part``, checked
  (size and sha256) and renamed into place; files it does not list are removed; the manifest is written last. A
  pull of an unchanged store downloads the manifest only. An interrupted pull leaves no manifest, so no store.
* **Catalogs** (``collection.json``, :mod:`indexer.catalog`): a push writes each shard under ``URL/shards/<shard>/``
  and rewrites the items' ``store`` hrefs to it, so the copy is self-contained wherever the shards lay; ``graph/``
  (a global graph) and ``items/`` follow, ``collection.json`` last (and deleted first). A pull mirrors the layout
  below ``DIR``; the items' hrefs must stay inside the catalog's URL, and each shard's manifest must have the
  sha256 its item records.

Paths inside a remote manifest or catalog are relative, ``/``-separated and may not leave the store (``..``):
what a remote lists never writes outside ``DIR``.

Credentials and endpoints come from fsspec's configuration, not from agloc: for S3 the usual ``AWS_*`` variables
or ``~/.aws``; another S3-compatible endpoint (MinIO, Ceph, a cloud's own) with ``FSSPEC_S3_ENDPOINT_URL=...``
(fsspec reads ``FSSPEC_<PROTOCOL>_<OPTION>`` variables and ``~/.config/fsspec/*.json``). A protocol needs its
fsspec implementation installed: ``s3fs`` for ``s3://`` (``pip install 'agloc[s3]'``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import posixpath
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from indexer.store import MANIFEST, StoreError
from model.files import atomic_bytes, sha256_file

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
T = TypeVar("T")
SHARDS_PREFIX = "shards"
"""Where a pushed catalog keeps its shard stores, relative to the catalog's URL."""
PULL_MARK = ".agloc-pull"
"""Suffix of a pull's lock file beside its directory (``DIR.agloc-pull``, holding the URL). A pull replaces the
files of a directory that has one, or that holds a store or a catalog; it refuses any other non-empty directory
(it never deletes what agloc did not write)."""


class RemoteError(StoreError):
    """A push or pull that cannot be done; the message names the URL or file and says why."""


def is_url(path: str | os.PathLike[str]) -> bool:
    """True for ``scheme://...`` (an object-store or other fsspec URL), False for a local path."""
    return isinstance(path, str) and bool(_URL.match(path))


@dataclass(frozen=True)
class Remote:
    """An fsspec filesystem and a root path on it (the URL without its scheme)."""

    fs: Any
    root: str
    url: str

    @classmethod
    def open(cls, url: str) -> Remote:
        """The filesystem of ``url`` (options from fsspec's config); :class:`RemoteError` when its protocol's
        package is missing."""
        import fsspec.core

        try:
            fs, root = fsspec.core.url_to_fs(url)
        except (ImportError, ValueError) as exc:
            raise RemoteError(f"{url}: cannot open ({exc}; for s3:// install s3fs: pip install 'agloc[s3]')") from exc
        return cls(fs, root.rstrip("/"), url.rstrip("/"))

    def child(self, rel: str) -> Remote:
        """The remote at ``rel`` below this one."""
        return Remote(self.fs, f"{self.root}/{rel}", f"{self.url}/{rel}")

    def path(self, rel: str) -> str:
        return f"{self.root}/{rel}"

    def read(self, rel: str) -> bytes | None:
        """The bytes of ``rel``, None when it does not exist."""
        return self._unless_missing("read", rel, lambda: bytes(self.fs.cat_file(self.path(rel))))

    def write(self, rel: str, data: bytes) -> None:
        with self._guard("write", rel):
            self._parent(rel)
            self.fs.pipe_file(self.path(rel), data)

    def upload(self, local: Path, rel: str) -> None:
        with self._guard("upload", rel):
            self._parent(rel)
            self.fs.put_file(str(local), self.path(rel))

    def delete(self, rel: str) -> None:
        """Remove ``rel`` if it exists."""
        self._unless_missing("delete", rel, lambda: self.fs.rm_file(self.path(rel)))

    def download(self, rel: str, local: Path) -> None:
        try:
            with self._guard("download", rel):
                self.fs.get_file(self.path(rel), str(local))
        except FileNotFoundError as exc:
            raise RemoteError(f"{self.url}/{rel}: listed but missing (the remote store is incomplete)") from exc

    def size(self, rel: str) -> int | None:
        """Bytes of ``rel``, None when it does not exist."""
        return self._unless_missing("stat", rel, lambda: int(self.fs.size(self.path(rel))))

    def _parent(self, rel: str) -> None:
        parent = posixpath.dirname(self.path(rel))
        if parent:
            self.fs.makedirs(parent, exist_ok=True)

    def _unless_missing(self, what: str, rel: str, call: Callable[[], T]) -> T | None:
        """``call()`` under :meth:`_guard`; None when ``rel`` does not exist."""
        try:
            with self._guard(what, rel):
                return call()
        except FileNotFoundError:
            return None

    @contextlib.contextmanager
    def _guard(self, what: str, rel: str) -> Iterator[None]:
        """Any failure of the filesystem (network, credentials, permissions) as :class:`RemoteError` naming the
        URL; ``FileNotFoundError`` passes through for the caller to decide."""
        try:
            yield
        except FileNotFoundError:
            raise
        except Exception as exc:  # fsspec implementations raise their own types (botocore, aiohttp, ...)
            raise RemoteError(f"{self.url}/{rel}: cannot {what} ({type(exc).__name__}: {exc})") from exc


def _json(raw: bytes, where: str) -> Any:
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise RemoteError(f"{where}: unreadable JSON ({exc})") from None


def safe_relpath(rel: str, where: str) -> str:
    """``rel`` when it is a relative ``/``-path that stays below its root (no ``..``, no absolute, no ``\\``);
    :class:`RemoteError` naming ``where`` otherwise."""
    norm = posixpath.normpath(rel)
    if (not rel or rel.startswith("/") or "\\" in rel or norm == "." or norm.startswith("../") or norm == ".."
            or _URL.match(rel)):
        raise RemoteError(f"{where}: path {rel!r} leaves the store (paths must be relative and stay inside)")
    return norm


# --------------------------------------------------------------------------------------------- stores


def _files(manifest: dict[str, Any], where: str) -> dict[str, tuple[int, str]]:
    """``{relative path: (size, sha256)}`` of the manifest's ``files``, paths checked."""
    out: dict[str, tuple[int, str]] = {}
    for rel, ent in (manifest.get("files") or {}).items():
        out[safe_relpath(str(rel), where)] = (int(ent["size"]), str(ent["sha256"]))
    return out


def _validated(raw: bytes, where: str) -> dict[str, Any]:
    """A remote manifest's JSON, checked as a store manifest (:class:`indexer.manifest.StoreManifest`)."""
    from pydantic import ValidationError

    from indexer.manifest import StoreManifest, validation_problems

    try:
        doc = json.loads(raw.decode("utf-8"))
        StoreManifest.model_validate(doc)
    except (UnicodeDecodeError, ValueError) as exc:
        problem = validation_problems(exc) if isinstance(exc, ValidationError) else str(exc)
        raise RemoteError(f"{where}: not an agloc store manifest ({problem})") from None
    return doc


def push_store(local: str | os.PathLike[str], remote: Remote, progress: Any = None, *, full: bool = False) -> int:
    """Copy the store at ``local`` to ``remote`` (module docstring: order and commit marker); returns the bytes
    uploaded. A file the old remote manifest lists with the same size and sha256, at that size remotely, is not
    uploaded again unless ``full`` (which mends a remote file damaged in place). :class:`RemoteError` for a local
    store that fails verification."""
    from indexer.store import verify_store

    root = Path(local)
    report = verify_store(root)
    if not report.ok:
        raise RemoteError(f"{root}: the store fails verification, not pushed ({'; '.join(report.problems[:3])})")
    manifest_bytes = (root / MANIFEST).read_bytes()
    new = _files(json.loads(manifest_bytes), str(root / MANIFEST))
    old = _remote_files(remote)
    remote.delete(MANIFEST)
    sent = 0
    for rel, (size, sha) in sorted(new.items()):
        if not full and old.get(rel) == (size, sha) and remote.size(rel) == size:
            continue
        remote.upload(root / rel, rel)
        sent += size
        if progress is not None:
            progress.update(size)
    remote.write(MANIFEST, manifest_bytes)
    for rel in sorted(set(old) - set(new)):
        remote.delete(rel)
    return sent + len(manifest_bytes)


def _remote_files(remote: Remote) -> dict[str, tuple[int, str]]:
    """What the remote manifest lists (empty without one, or when it does not read: it is replaced anyway)."""
    raw = remote.read(MANIFEST)
    try:
        return _files(_json(raw, remote.url), remote.url) if raw is not None else {}
    except (RemoteError, KeyError, TypeError, ValueError, AttributeError):
        return {}


def pull_store(remote: Remote, local: str | os.PathLike[str], progress: Any = None,
               expected_manifest_sha256: str | None = None) -> None:
    """Make ``local`` a copy of the store at ``remote`` (module docstring).
    ``expected_manifest_sha256``: refuse a manifest with another sha256 (a catalog item's record)."""
    root = Path(local)
    raw = remote.read(MANIFEST)
    if raw is None:
        raise RemoteError(f"{remote.url}: no {MANIFEST} (not an agloc store, or a push is under way)")
    if expected_manifest_sha256 is not None and hashlib.sha256(raw).hexdigest() != expected_manifest_sha256:
        raise RemoteError(f"{remote.url}/{MANIFEST}: sha256 differs from the catalog item's record (the shard was"
                          " replaced after the catalog was written; push the catalog again)")
    want = _files(_validated(raw, f"{remote.url}/{MANIFEST}"), f"{remote.url}/{MANIFEST}")
    root.mkdir(parents=True, exist_ok=True)
    have = _local_files(root)
    (root / MANIFEST).unlink(missing_ok=True)
    for rel, entry in sorted(want.items()):
        fetch_file(remote, rel, root / rel, entry, trusted=have.get(rel) == entry, progress=progress)
    _remove_unlisted(root, set(want))
    atomic_bytes(root / MANIFEST, raw)


def fetch_file(remote: Remote, rel: str, target: Path, entry: tuple[int, str], *, trusted: bool = False,
               progress: Any = None) -> None:
    """Download ``rel`` to ``target`` unless ``target`` already has ``entry`` (size, sha256) — taken on trust from an
    earlier pull's manifest when ``trusted``, else hashed. The download goes to
    ``NAME.part``, is checked and renamed into place."""
    size, sha = entry
    if target.is_file() and target.stat().st_size == size and (trusted or sha256_file(target) == sha):
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    remote.download(rel, part)
    if part.stat().st_size != size or sha256_file(part) != sha:
        part.unlink()
        raise RemoteError(f"{remote.url}/{rel}: size or sha256 differs from what the remote lists (being replaced by"
                          " a push, or damaged: agloc push --full uploads every file again)")
    os.replace(part, target)
    if progress is not None:
        progress.update(size)


def _claim(root: Path) -> None:
    """Refuse to pull into ``root`` when it is a non-empty directory that is not agloc's (:data:`PULL_MARK`)."""
    from indexer.catalog import COLLECTION

    if not root.is_dir() or root.with_name(root.name + PULL_MARK).is_file():
        return
    if any((root / name).is_file() for name in (MANIFEST, COLLECTION)) or not any(root.iterdir()):
        return
    raise RemoteError(f"{root}: not empty and not an agloc store, catalog or pulled copy; pull into a new directory")


def _local_files(root: Path) -> dict[str, tuple[int, str]]:
    """The files a previous pull left at ``root``, as its manifest lists them (empty without one)."""
    try:
        return _files(json.loads((root / MANIFEST).read_text(encoding="utf-8")), str(root / MANIFEST))
    except (OSError, ValueError, KeyError, TypeError, RemoteError):
        return {}


def _remove_unlisted(root: Path, keep: set[str]) -> None:
    """Remove the files below ``root`` that are not in ``keep`` (relative paths), then empty folders."""
    for p in sorted(root.rglob("*"), reverse=True):
        rel = p.relative_to(root).as_posix()
        if p.is_dir() and not p.is_symlink():
            if not any(p.iterdir()):
                p.rmdir()
        elif rel not in keep:
            p.unlink()


# --------------------------------------------------------------------------------------------- catalogs


def push(local: str | os.PathLike[str], url: str, *, progress: bool = False, full: bool = False) -> int:
    """Push the store or catalog at ``local`` to ``url``; returns the bytes uploaded (``full``: every file, see
    :func:`push_store`)."""
    from indexer.catalog import is_catalog
    from indexer.index_plan import progress_bar

    remote = Remote.open(url)
    with progress_bar(_local_bytes(local), f"push {url}", progress, "B") as bar:
        if is_catalog(local):
            return _push_catalog(Path(local), remote, bar, full)
        return push_store(local, remote, bar, full=full)


def _push_catalog(root: Path, remote: Remote, bar: Any, full: bool) -> int:
    """Shards under ``shards/``, the global graph, the items (``store`` hrefs rewritten), ``collection.json`` last
    (deleted first); returns the bytes uploaded."""
    from indexer.catalog import COLLECTION, read_collection

    coll, shards = read_collection(root)
    remote.delete(COLLECTION)
    sent = 0
    for shard in shards:
        sent += push_store(shard.path, remote.child(f"{SHARDS_PREFIX}/{shard.shard_id}"), bar, full=full)
    for rel in sorted(_graph_entries(coll, str(root))):
        remote.upload(root / rel, rel)
        sent += (root / rel).stat().st_size
    for link, shard in zip(_item_links(coll, str(root)), shards, strict=True):
        item = json.loads((root / link).read_text(encoding="utf-8"))
        href = posixpath.relpath(f"{SHARDS_PREFIX}/{shard.shard_id}", posixpath.dirname(link) or ".")
        item["assets"]["store"]["href"] = href
        item["assets"]["manifest"]["href"] = f"{href}/{MANIFEST}"
        body = (json.dumps(item, indent=1) + "\n").encode("utf-8")
        remote.write(link, body)
        sent += len(body)
    body = (root / COLLECTION).read_bytes()
    remote.write(COLLECTION, body)
    return sent + len(body)


def pull(url: str, local: str | os.PathLike[str], *, progress: bool = False) -> Path:
    """Make ``local`` a copy of the store or catalog at ``url`` (module docstring) and return it. A lock file
    beside ``local`` (:data:`PULL_MARK`) makes concurrent pulls into one directory wait for each other."""
    from indexer.catalog import CATALOG_FORMAT, COLLECTION, CatalogError, read_collection
    from indexer.index_plan import progress_bar

    remote = Remote.open(url)
    root = Path(local)
    with _locked(root, url):
        raw = remote.read(COLLECTION)
        if raw is None:
            with progress_bar(None, f"pull {url}", progress, "B") as bar:
                pull_store(remote, root, bar)
            return root
        coll = _json(raw, f"{url}/{COLLECTION}")
        if not isinstance(coll, dict) or coll.get("agloc:format") != CATALOG_FORMAT:
            raise RemoteError(f"{url}/{COLLECTION}: not an {CATALOG_FORMAT} collection")
        with progress_bar(None, f"pull {url}", progress, "B") as bar:
            _pull_catalog(remote, root, coll, bar)
        atomic_bytes(root / COLLECTION, raw)
    try:
        read_collection(root)
    except CatalogError as exc:
        raise RemoteError(f"{url}: the pulled catalog does not read ({exc})") from exc
    return root


def _pull_catalog(remote: Remote, root: Path, coll: dict[str, Any], bar: Any) -> None:
    """The items, shard stores and global graph of the collection ``coll`` into ``root`` (``collection.json``
    removed first; the caller writes it last)."""
    from indexer.catalog import COLLECTION

    root.mkdir(parents=True, exist_ok=True)
    (root / COLLECTION).unlink(missing_ok=True)
    for link in _item_links(coll, f"{remote.url}/{COLLECTION}"):
        where = f"{remote.url}/{link}"
        item_raw = remote.read(link)
        if item_raw is None:
            raise RemoteError(f"{where}: the collection links a missing item")
        item = _json(item_raw, where)
        try:
            href, manifest_sha = str(item["assets"]["store"]["href"]), str(item["properties"]["agloc:manifest_sha256"])
        except (KeyError, TypeError) as exc:
            raise RemoteError(f"{where}: not an agloc shard item (no {exc})") from None
        store_rel = safe_relpath(posixpath.join(posixpath.dirname(link), href), where)
        pull_store(remote.child(store_rel), root / store_rel, bar, expected_manifest_sha256=manifest_sha)
        (root / link).parent.mkdir(parents=True, exist_ok=True)
        atomic_bytes(root / link, item_raw)
    for rel, entry in _graph_entries(coll, remote.url).items():
        fetch_file(remote, rel, root / rel, entry, progress=bar)


def prepare_push_target(cfg: Any) -> None:
    """Check an indexing job's URL (``cfg.push_to``; ``cfg``: :class:`indexer.index_plan.IndexConfig`) as
    ``agloc index`` checks a local ``--out``: without ``--append`` no store may be there; with it a store must be,
    and the work directory ``cfg.out`` is made a copy of it first (a pull: only what changed is downloaded)."""
    from indexer.catalog import COLLECTION

    url, work = str(cfg.push_to), Path(cfg.out)
    remote = Remote.open(url)
    if remote.read(COLLECTION) is not None:
        raise RemoteError(f"{url} holds a catalog; agloc index writes a store (catalog build/split, then push)")
    exists = remote.read(MANIFEST) is not None
    if not cfg.append:
        if exists:
            raise RemoteError(f"{url} holds a store; pass --append to add ALS files to it, or choose another --out")
        if work.exists() and not cfg.resume:
            raise RemoteError(f"{work}, the work directory for {url}, holds a store that was not pushed: push it"
                              f" (agloc push {work} {url}) or remove the directory")
        return
    if not exists:
        raise RemoteError(f"--append: {url} holds no store; build it first")
    if not cfg.resume:
        pull(url, work, progress=cfg.progress)


def _item_links(coll: dict[str, Any], where: str) -> list[str]:
    """The collection's item hrefs, relative to the catalog (checked to stay inside)."""
    return [safe_relpath(str(link["href"]), where) for link in coll.get("links") or [] if link.get("rel") == "item"]


def _graph_entries(coll: dict[str, Any], where: str) -> dict[str, tuple[int, str]]:
    """``{relative path: (size, sha256)}`` of a catalog's global graph files (empty without one)."""
    entry = coll.get("agloc:graph") or {}
    gdir = safe_relpath(str(entry.get("dir", "graph")), where) if entry else ""
    return {safe_relpath(f"{gdir}/{name}", where): (int(e["size"]), str(e["sha256"]))
            for name, e in (entry.get("files") or {}).items()}


def _local_bytes(local: str | os.PathLike[str]) -> int:
    """Bytes below ``local`` (a progress total; shards outside a catalog's directory are not counted)."""
    return sum(p.stat().st_size for p in Path(local).rglob("*") if p.is_file())


@contextlib.contextmanager
def _locked(root: Path, url: str) -> Iterator[None]:
    """Hold the pull's lock file beside ``root`` (:data:`PULL_MARK`; concurrent pulls into one directory wait for
    each other), after checking that ``root`` may be pulled into; the file is left as the directory's mark."""
    _claim(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.with_name(root.name + PULL_MARK), "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            fh.seek(0)
            fh.truncate()
            fh.write((url + "\n").encode("utf-8"))
            fh.flush()
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def cache_path(url: str, cache_dir: str | os.PathLike[str]) -> Path:
    """The directory below ``cache_dir`` that holds the local copy of ``url``: its last path part and a hash of
    the whole URL (``city-3f2a9c1b04d7``)."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", url.rstrip("/").rsplit("/", 1)[-1]).strip("-.") or "store"
    return Path(cache_dir) / f"{name}-{hashlib.sha256(url.rstrip('/').encode()).hexdigest()[:12]}"


def build_dir(url: str, work_dir: str | os.PathLike[str] | None) -> Path:
    """Where ``agloc index --out URL`` builds the store: ``work_dir``, else a folder for the URL below
    ``default_cache_dir() / "build"``."""
    return Path(work_dir) if work_dir else cache_path(url, default_cache_dir() / "build")


def default_cache_dir() -> Path:
    """``AGLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/agloc``, else ``~/.cache/agloc``."""
    env = os.environ.get("AGLOC_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "agloc"
