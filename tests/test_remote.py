"""Stores and catalogs in object storage (indexer.remote) against a local S3-compatible server (moto): push and
pull file for file, only what changed, the manifest as commit marker, corrupt or hostile remotes refused, a
catalog made self-contained, and `agloc serve s3://...` answering from the pulled copy."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import fsspec
import httpx
import numpy as np
import pytest
from service_fixtures import (
    LiveServer,
    ground_scan,
    ply_bytes,
    shared_raster_world_and_store,
    shared_world_and_store,
    tile_centers,
)

from indexer.catalog import COLLECTION, Catalog, build_catalog, read_collection, split_store
from indexer.localizer import Localizer
from indexer.remote import Remote, RemoteError, cache_path, pull, push
from indexer.store import MANIFEST, Store, StoreError, verify_store
from model.handcrafted import HandcraftedEmbedder
from service.app import create_app
from service.cli import main as cli_main
from service.settings import ServiceSettings


def _files(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` by relative path."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _keys(url: str) -> set[str]:
    """The object keys below ``url``, relative to it."""
    fs, root = fsspec.core.url_to_fs(url)
    return {k[len(root) + 1:] for k in fs.find(root)}


class _Downloads:
    """Counts the files :meth:`Remote.download` fetches (by relative path)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.names: list[str] = []
        real = Remote.download

        def counted(remote: Remote, rel: str, local: Path) -> None:
            self.names.append(rel)
            real(remote, rel, local)

        monkeypatch.setattr(Remote, "download", counted)


def test_push_then_pull_copies_every_file_and_only_changes_move(s3_url: str, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    _, store = shared_raster_world_and_store()
    size = sum(p.stat().st_size for p in store.rglob("*") if p.is_file())
    sent = push(store, s3_url)
    assert sent == size
    assert _keys(s3_url) == set(_files(store))
    downloads = _Downloads(monkeypatch)
    copy = pull(s3_url, tmp_path / "copy")
    assert _files(copy) == _files(store)
    assert verify_store(copy).ok
    assert sorted(downloads.names) == sorted(json.loads((store / MANIFEST).read_text())["files"])
    downloads.names.clear()
    pull(s3_url, copy)  # unchanged: the manifest is read, no file downloaded
    assert downloads.names == [] and _files(copy) == _files(store)
    assert push(store, s3_url) == (store / MANIFEST).stat().st_size  # unchanged: only the manifest again


def test_a_push_replaces_the_remote_store_and_a_pull_follows(s3_url: str, tmp_path: Path) -> None:
    """Raster store, then a store without rasters at the same URL: the remote loses rasters/, and a pull into the
    earlier copy leaves exactly the new store (stale files removed)."""
    _, with_rasters = shared_raster_world_and_store()
    _, plain = shared_world_and_store()
    push(with_rasters, s3_url)
    copy = pull(s3_url, tmp_path / "copy")
    assert any(k.startswith("rasters/") for k in _files(copy))
    push(plain, s3_url)
    assert _keys(s3_url) == set(_files(plain))
    pull(s3_url, copy)
    assert _files(copy) == _files(plain) and not (copy / "rasters").exists()
    with Store.open(copy) as st, Store.open(plain) as ref:
        assert st.rasters is None and len(st) == len(ref)


def test_a_corrupt_remote_file_leaves_no_store(s3_url: str, tmp_path: Path) -> None:
    _, store = shared_world_and_store()
    push(store, s3_url)
    fs, root = fsspec.core.url_to_fs(s3_url)
    data = bytearray(fs.cat_file(f"{root}/descriptors.npy"))
    data[-5] ^= 0x10
    fs.pipe_file(f"{root}/descriptors.npy", bytes(data))
    with pytest.raises(RemoteError, match="descriptors.npy: size or sha256 differs"):
        pull(s3_url, tmp_path / "copy")
    assert not (tmp_path / "copy" / MANIFEST).exists()
    with pytest.raises(StoreError, match="not an agloc store"):
        Store.open(tmp_path / "copy")
    push(store, s3_url)  # the remote manifest lists the file unchanged: not uploaded again
    with pytest.raises(RemoteError, match="push --full"):
        pull(s3_url, tmp_path / "copy")
    assert push(store, s3_url, full=True) == sum(len(b) for b in _files(store).values())
    assert _files(pull(s3_url, tmp_path / "copy")) == _files(store)


def test_refusals(s3_url: str, tmp_path: Path) -> None:
    """A store failing verification is not pushed; a remote manifest naming a path outside the store is refused
    before anything is written; a pull does not touch a directory it did not write; no store at the URL."""
    _, store = shared_world_and_store()
    bad = tmp_path / "bad"
    shutil.copytree(store, bad)
    (bad / "tiles.sqlite").write_bytes(b"x" * (bad / "tiles.sqlite").stat().st_size)
    with pytest.raises(RemoteError, match="fails verification"):
        push(bad, s3_url)
    assert _keys(s3_url) == set()
    with pytest.raises(RemoteError, match="no manifest.json"):
        pull(s3_url, tmp_path / "none")

    push(store, s3_url)
    fs, root = fsspec.core.url_to_fs(s3_url)
    manifest = json.loads((store / MANIFEST).read_text())
    manifest["files"]["../escaped.txt"] = {"size": 1, "sha256": "0" * 64}
    fs.pipe_file(f"{root}/{MANIFEST}", json.dumps(manifest).encode())
    with pytest.raises(RemoteError, match="leaves the store"):
        pull(s3_url, tmp_path / "deep" / "copy")
    assert not (tmp_path / "deep" / "escaped.txt").exists() and not (tmp_path / "deep" / "copy").exists()

    push(store, s3_url)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(RemoteError, match="not empty and not an agloc store"):
        pull(s3_url, mine)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    assert cli_main(["pull", s3_url, str(mine), "--no-progress"]) == 2


def test_a_catalog_is_pushed_self_contained_and_served_from_s3(s3_url: str, tmp_path: Path) -> None:
    """A catalog whose shards lie outside its directory goes up with its shards under shards/; the pulled copy
    opens, answers as the local catalog does, and `agloc serve`'s loader serves it from the URL."""
    world, store = shared_world_and_store()
    c = tile_centers(world)
    mid_e = float(np.median(np.unique(c[:, 0]))) + 1.0
    split = split_store(store, tmp_path / "split", block_m=1000.0, origin=(mid_e - 1000.0, float(c[:, 1].min()) - 500))
    shard_paths = [s.path for s in read_collection(split)[1]]
    local = build_catalog(tmp_path / "elsewhere" / "cat", shard_paths, graph="global")
    assert all(".." in json.loads(p.read_text())["assets"]["store"]["href"] for p in (local / "items").glob("*.json"))

    assert cli_main(["push", str(local), s3_url, "--no-progress"]) == 0
    assert {k.split("/")[0] for k in _keys(s3_url)} == {COLLECTION, "items", "shards", "graph"}
    copy = pull(s3_url, tmp_path / "copy")
    emb = HandcraftedEmbedder()
    e, n = float(c[-1, 0]), float(c[-1, 1])
    scan = ground_scan(world, e, n)
    from indexer.io import PointCloud

    with Catalog.open(local) as a, Catalog.open(copy) as b:
        assert len(a.stores) == len(b.stores) == 2
        ra = Localizer(a, emb).localize(PointCloud(xyz=scan), top_k=5, verify=False)
        rb = Localizer(b, emb).localize(PointCloud(xyz=scan), top_k=5, verify=False)
        assert [m.tile_id for m in ra.matches] == [m.tile_id for m in rb.matches]

    cache = tmp_path / "cache"
    settings = ServiceSettings(store=s3_url, cache_dir=cache, parse_sandbox=False)
    with LiveServer(create_app(settings)) as srv, httpx.Client(base_url=srv.url, timeout=60) as cl:
        ready = cl.get("/readyz")
        assert ready.status_code == 200, ready.text
        assert sum(s["tiles"] for s in ready.json()["shards"]) == len(c)
        r = cl.post("/localize", params={"verify": "false"}, files={"file": ("scan.ply", ply_bytes(scan))})
        assert r.status_code == 200, r.text
        assert [m["tile_id"] for m in r.json()["matches"][:5]] == [m.tile_id for m in ra.matches]
    assert (cache_path(s3_url, cache) / COLLECTION).is_file()


def test_serve_names_the_url_that_cannot_be_pulled(s3_url: str, tmp_path: Path) -> None:
    from service.app import ResourceError, load_resources

    with pytest.raises(ResourceError, match=f"{s3_url}: no manifest.json"):
        load_resources(ServiceSettings(store=s3_url, cache_dir=tmp_path))
