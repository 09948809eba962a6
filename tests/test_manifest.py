"""The store manifest as a typed, versioned model (indexer.manifest.StoreManifest): written and read back equal and
byte for byte, old/foreign versions refused with the rebuild message, missing and unknown fields refused (but the
open ``extra`` section kept as given), and the stores already on disk parse unchanged (read-only)."""

from __future__ import annotations

import json
import shutil
import typing
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from test_store import MODEL, _desc, _records

from indexer import store as st
from indexer.manifest import FORMAT_NAME, FORMAT_VERSION, ManifestExtra, StoreManifest

REPO = Path(__file__).resolve().parents[1]
EXISTING = sorted({*REPO.glob("data/stores/*/manifest.json"), *REPO.glob("bench/out/pose/store/manifest.json")})
EXTRA = {"calibration": {"radius_m_90": 44.0, "pose": None}, "crs": None, "note": ["kept", 1]}


def _build(out: Path, **kw: object) -> Path:
    recs = _records(4, 3)
    kw = {"sources": [{"path": "/data/a.laz", "size_bytes": 10, "sha256": "00"}], "extra": EXTRA, **kw}
    return st.build_store(out, descriptors=_desc(len(recs)), tiles=recs, model=MODEL, city="calgary",
                          utm_epsg=32611, tile_size=100.0, stride=19.0, min_points=1000,
                          created_utc="2026-01-01T00:00:00Z", **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build(tmp_path_factory.mktemp("m") / "store",
                  skipped_sources=[{"path": "/data/b.laz", "name": "b.laz", "reason": "truncated"}])


def _copy_with(src: Path, dst: Path, edit: typing.Callable[[dict], None]) -> Path:
    shutil.copytree(src, dst)
    m = json.loads((dst / st.MANIFEST).read_text())
    edit(m)
    (dst / st.MANIFEST).write_text(json.dumps(m))
    return dst


def test_round_trip_typed_and_bytes(small: Path) -> None:
    text = (small / st.MANIFEST).read_text()
    m = st.read_manifest(small)
    assert isinstance(m, StoreManifest) and m == StoreManifest.model_validate(json.loads(text))
    assert m.dumps() == text  # the JSON written is the model's, key for key
    assert m.format == FORMAT_NAME and m.format_version == FORMAT_VERSION
    assert m.counts.tiles == m.counts.descriptors == m.counts.faiss_ntotal == m.counts.graph_rows == 12
    assert m.counts.sources == 1 and m.sources[0].path == "/data/a.laz" and m.sources[0].name is None
    assert "name" not in json.loads(text)["sources"][0]  # optional keys left out when not given
    assert m.index.type == "flat" and m.index.nlist is None and set(json.loads(text)["index"]) == {"type", "metric"}
    assert m.graph is not None and m.graph.k_max == 11 and m.rasters is None
    assert m.skipped_sources[0].reason == "truncated"
    assert m.model.name == MODEL.name and m.model.sha256 == MODEL.sha256 and m.descriptor_dim == 32
    assert m.extra.calibration == EXTRA["calibration"] and m.extra.given("crs") and not m.extra.given("ground")
    assert m.extra.to_json() == EXTRA and json.loads(text)["extra"] == EXTRA  # unknown extra keys kept as given
    with st.Store.open(small) as s:
        assert s.info == m and s.manifest == json.loads(text)
    with pytest.raises(ValidationError):
        m.city = "elsewhere"  # type: ignore[misc]


def test_format_version_literal_matches_the_constant() -> None:
    assert typing.get_args(StoreManifest.model_fields["format_version"].annotation) == (FORMAT_VERSION,)


@pytest.mark.parametrize(("version", "message"), [
    (1, r"version 1 is older than this agloc's version 2 .*rebuild the store.*agloc index ALS_FILES\.\.\. --out"),
    (3, r"version 3 is not supported by this agloc \(it reads version 2\)"),
    ("2", r"version 2 is not supported"),
])
def test_wrong_version_refused(tmp_path: Path, small: Path, version: object, message: str) -> None:
    bad = _copy_with(small, tmp_path / "s", lambda m: m.update(format_version=version))
    for fn in (st.read_manifest, st.Store.open):
        with pytest.raises(st.StoreError, match=message):
            fn(bad)
    assert not st.verify_store(bad).ok


def test_foreign_format_refused(tmp_path: Path, small: Path) -> None:
    bad = _copy_with(small, tmp_path / "s", lambda m: m.update(format="other"))
    with pytest.raises(st.StoreError, match="not an agloc store .*'other'"):
        st.read_manifest(bad)
    (bad / st.MANIFEST).write_text("[1, 2]")
    with pytest.raises(st.StoreError, match="not an agloc store"):
        st.read_manifest(bad)


@pytest.mark.parametrize(("edit", "field"), [
    (lambda m: m.update(surprise=1), "surprise"),  # an unknown top-level field
    (lambda m: m.pop("counts"), "counts"),  # a missing one
    (lambda m: m["index"].update(kind="hnsw"), r"index\.kind"),  # an unknown key in a fixed section
    (lambda m: m["counts"].update(tiles="many"), r"counts\.tiles"),  # a wrong type
    (lambda m: m["sources"][0].pop("sha256"), r"sources\.0\.sha256"),
    (lambda m: m["files"]["descriptors.npy"].update(size=-1), r"files\.descriptors\.npy\.size"),
])
def test_missing_unknown_and_wrong_fields_refused(tmp_path: Path, small: Path, edit: typing.Callable[[dict], None],
                                                  field: str) -> None:
    bad = _copy_with(small, tmp_path / "s", edit)
    with pytest.raises(st.StoreError, match=rf"invalid manifest \(.*{field}"):
        st.Store.open(bad)
    rep = st.verify_store(bad)
    assert not rep.ok and "invalid manifest" in rep.problems[0]


def test_extra_section_is_open(tmp_path: Path, small: Path) -> None:
    ok = _copy_with(small, tmp_path / "s", lambda m: m["extra"].update(future={"x": 1}))
    m = st.read_manifest(ok)
    assert m.extra.model_extra == {"note": ["kept", 1], "future": {"x": 1}}
    assert m.to_json()["extra"]["future"] == {"x": 1}
    with pytest.raises(ValidationError):
        ManifestExtra(block=[1])  # the typed keys are checked


def test_bad_records_refused_before_writing(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="crs"):
        _build(tmp_path / "a", sources=[{"path": "a.laz", "size_bytes": 1, "sha256": "00", "crs": "EPSG:2056"}])
    with pytest.raises(ValidationError, match="reason"):
        _build(tmp_path / "b", skipped_sources=[{"path": "b.laz", "name": "b.laz"}])
    with pytest.raises(ValidationError, match="batch_size"):
        _build(tmp_path / "c", extra={"batch_size": "big"})
    assert not any(p.exists() for p in (tmp_path / "a", tmp_path / "b", tmp_path / "c"))


def test_ivfpq_section_round_trips(tmp_path: Path) -> None:
    recs = _records(30, 22)
    x = np.random.default_rng(0).standard_normal((len(recs), 32)).astype(np.float32)
    path = st.build_store(tmp_path / "s", descriptors=x, tiles=recs, model=MODEL, city="c", utm_epsg=32611,
                          tile_size=100.0, stride=19.0, min_points=1000, index="ivfpq",
                          created_utc="2026-01-01T00:00:00Z")
    m = st.read_manifest(path)
    assert m.index.type == "ivfpq" and m.index.nlist and m.index.nprobe and m.extra.to_json() == {}
    assert m.dumps() == (path / st.MANIFEST).read_text()


@pytest.mark.skipif(not EXISTING, reason="no stores under data/stores or bench/out/pose/store")
@pytest.mark.parametrize("manifest", EXISTING, ids=[p.parent.name for p in EXISTING])
def test_existing_store_manifest_parses_unchanged(manifest: Path) -> None:
    text = manifest.read_text()  # read only: nothing is written into these stores
    m = st.read_manifest(manifest.parent)
    assert m.dumps() == text
    assert m.counts.tiles > 0 and m.model.descriptor_dim == m.descriptor_dim
    assert m.graph is None or m.graph.rows == m.counts.graph_rows
