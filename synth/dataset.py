"""Data-set writer: synthetic cities → a training / evaluation set in the CS-Campus3D on-disk layout.

Input: synthetic-city directories (``agloc synth`` output, laid out as :mod:`synth.city` documents);
read: ``city.json``, ``als/*.laz``, ``ground/poses.csv`` and the ground scans ``ground/<traj>/<scan>.ply``.

Preprocessing is :func:`model.preprocess.preprocess_submap`, exactly as the indexer and the service
use it: ALS database submaps on the UTM grid (:func:`indexer.tiling.iter_tiles`) with the
``classification`` ground method (synthetic ALS is classified); ground submaps with ``fast`` (the
service's query method), centred on the sensor, cropped to the same 100 m square. Ground scans are
rotated by their pose yaw into the east/north frame (``rotate_to_enu``), like CS-Campus3D, whose
ground and aerial submaps share orientation.

Output: the layout defined in :mod:`model.campus3d` (the reader the model trains and evaluates on; the
file names come from there), with ``out_dir`` as its ``root``. What this writer chooses within it:
sequences are ``<city>_aerial`` and ``<city>_ground_<trajectory>``; the training catalogue lists
aerial submaps first, then ground submaps. Positives: same city and centre distance
``< positive_radius`` (100 m), self excluded; negatives: other cities, or same city at
``>= negative_radius``. Evaluation set ``k`` pairs database ``k`` (the aerial submaps of one city)
with query set ``k`` (that city's test ground submaps; positives in other cities' databases are
empty). Sets: first the train cities with test trajectories (within-city split by trajectory), then
whole held-out test cities.
"""

from __future__ import annotations

import csv
import json
import math
import pickle
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from scipy.spatial import cKDTree

from model.campus3d import BUILD_JSON, EVAL_DATABASE_PICKLE, EVAL_QUERY_PICKLE, SUBMAP_DIR, TRAIN_PICKLE
from model.contract import MIN_POINTS, N_POINTS, POSITIVE_RADIUS_M, STRIDE_M, TILE_SIZE_M
from model.errors import InvalidPointCloud, TooSparse


class DatasetConfig(BaseModel):
    """How :func:`build_dataset` (``agloc dataset``) cuts, preprocesses and pairs the submaps. Lengths in metres
    (UTM). Recorded in ``build.json`` as ``params`` (:meth:`params`: the resolved values, the defaults of
    ``negative_radius`` and ``ground_half_size`` filled in); ``test_trajectories`` is recorded per city, as its
    ``split``. Which cities are read and where the set is written are :func:`build_dataset`'s arguments."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    test_trajectories: tuple[str, ...] | None = Field(
        None, description="trajectory names of the within-city test split: 'traj3' (every train city) or "
        "'CITY:traj3' (one city); None: the last test_fraction of each city's sorted trajectories")
    test_fraction: float = Field(0.2, ge=0, le=1, description="test share of a city's trajectories when "
                                 "test_trajectories is None (ceil; at least one of two or more)")
    positive_radius: float = Field(POSITIVE_RADIUS_M, gt=0, description="m: same-city submaps whose centres lie "
                                   "closer than this are positives")
    negative_radius: float | None = Field(None, gt=0, description="m: same-city submaps at least this far apart "
                                          "are negatives (None: 2 x positive_radius; at least positive_radius)")
    stride: float = Field(STRIDE_M, gt=0, description="m: ALS grid stride (submap centres)")
    tile_size: float = Field(TILE_SIZE_M, gt=0, description="m: submap edge")
    ground_half_size: float | None = Field(None, gt=0, description="m: half edge of the square kept around a "
                                           "ground scan's sensor (None: tile_size / 2)")
    min_points: int = Field(MIN_POINTS, ge=1, description="minimum non-ground points per submap")
    n_points: int = Field(N_POINTS, ge=1, description="points per written submap (the .bin files)")
    edge_policy: Literal["center", "contained", "intersects"] = Field(
        "center", description="which grid centres at the data's edge get an ALS submap (indexer.tiling)")
    als_ground_method: Literal["classification", "csf", "fast"] = Field(
        "classification", description="ground removal of the ALS submaps (synthetic ALS is classified)")
    ground_method: Literal["classification", "csf", "fast"] = Field(
        "fast", description="ground removal of the ground submaps (the service's query method)")
    rotate_to_enu: bool = Field(True, description="rotate ground scans by their pose yaw into east/north")
    write_negatives: bool = Field(True, description="write the O(N^2) 'negatives' lists of the training pickle")
    scan_step: int = Field(1, ge=1, description="keep every k-th ground scan")
    workers: int = Field(2, ge=1, description="preprocessing processes (1 = inline)")

    @field_validator("test_trajectories")
    @classmethod
    def _trajectory_names(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        for t in v or ():
            if not t or t.startswith(":") or t.endswith(":"):
                raise ValueError(f"{t!r} is not a trajectory name ('traj3' or 'CITY:traj3')")
        return v

    @field_validator("negative_radius")
    @classmethod
    def _not_inside_positives(cls, v: float | None, info: ValidationInfo) -> float | None:
        pos = info.data.get("positive_radius")
        if v is not None and pos is not None and v < pos:
            raise ValueError(f"{v} m is less than the positive radius {pos} m (a pair would be both)")
        return v

    @property
    def effective_negative_radius(self) -> float:
        """``negative_radius``, or ``2 * positive_radius`` when unset (m)."""
        return 2.0 * self.positive_radius if self.negative_radius is None else float(self.negative_radius)

    @property
    def effective_ground_half_size(self) -> float:
        """``ground_half_size``, or ``tile_size / 2`` when unset (m)."""
        return self.tile_size / 2.0 if self.ground_half_size is None else float(self.ground_half_size)

    def params(self) -> dict[str, Any]:
        """``build.json``'s ``params``: every field but ``test_trajectories``, the defaults resolved."""
        return {
            "stride": self.stride, "tile_size": self.tile_size, "min_points": self.min_points,
            "n_points": self.n_points, "edge_policy": self.edge_policy, "als_ground_method": self.als_ground_method,
            "ground_method": self.ground_method, "rotate_to_enu": self.rotate_to_enu, "scan_step": self.scan_step,
            "workers": self.workers, "ground_half_size": self.effective_ground_half_size,
            "positive_radius": self.positive_radius, "negative_radius": self.effective_negative_radius,
            "test_fraction": self.test_fraction, "write_negatives": self.write_negatives,
        }

    @classmethod
    def from_params(cls, params: dict[str, Any], test_trajectories: Sequence[str] | None = None) -> DatasetConfig:
        """The config ``build.json``'s ``params`` records (:meth:`params` of the result equals ``params``)."""
        return cls.model_validate({**params, "test_trajectories": test_trajectories})


@dataclass
class WrittenSubmap:
    """The writer's record of one data-set submap it wrote (the reader's is
    :class:`model.campus3d.SubmapRecord`): rel_path (from out_dir), northing/easting (m, UTM), city, kind
    (``"aerial"`` | ``"ground"``), trajectory (ground only), n_real, n_nonground, ground_z (m)."""

    rel_path: str
    northing: float
    easting: float
    city: str
    kind: str
    trajectory: str = ""
    n_real: int = 0
    n_nonground: int = 0
    ground_z: float = 0.0


@dataclass
class CityResult:
    """Submaps written for one city, and what was skipped (``{"id": ..., "reason": ...}``)."""

    name: str
    seed: int | None
    aerial: list[WrittenSubmap] = field(default_factory=list)
    ground: list[WrittenSubmap] = field(default_factory=list)
    skipped_aerial: list[dict] = field(default_factory=list)
    skipped_ground: list[dict] = field(default_factory=list)


# ------------------------------------------------------------------------------------------- workers


def _preprocess_job(job: dict) -> dict:
    """Worker: preprocess one submap and write its .bin; returns metadata or the skip reason."""
    from model.preprocess import preprocess_submap

    try:
        sm = preprocess_submap(
            job["xyz"],
            job["center"],
            ground=job["ground"],
            classification=job.get("classification"),
            submap_id=job["id"],
            n_points=job["n_points"],
            half_size=job["tile_size"] / 2.0,
            min_points=job["min_points"],
            sensor_z=job.get("sensor_z"),
            crop_half_size=job.get("crop_half_size"),
        )
    except TooSparse as exc:
        return {"id": job["id"], "skipped": str(exc)}
    out = Path(job["out_path"])
    out.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(sm.points, dtype=np.float64).tofile(out)
    return {"id": job["id"], "n_real": sm.n_real, "n_nonground": sm.n_nonground, "ground_z": sm.ground_z}


def _run_jobs(jobs: Iterator[dict], workers: int, on_result: Callable[[dict, dict], None]) -> None:
    """Run jobs inline (workers <= 1) or on a process pool with a bounded queue (flat memory), in order: the
    indexer's preprocessing stream (``indexer.index_stream.ordered_map``)."""
    from indexer.index_stream import ordered_map

    metas = (({k: v for k, v in job.items() if k not in ("xyz", "classification")}, job) for job in jobs)
    for meta, res in ordered_map(_preprocess_job, metas, workers):
        on_result(meta, res)


# ------------------------------------------------------------------------------------------- cities


def read_city_json(city_dir: Path) -> dict:
    """``CITY/city.json`` as a dict ({} when absent)."""
    p = Path(city_dir) / "city.json"
    return json.loads(p.read_text()) if p.exists() else {}


def read_poses(city_dir: Path) -> list[dict]:
    """Rows of ``CITY/ground/poses.csv`` with numeric fields converted (easting, northing, z, yaw_rad m/rad)."""
    p = Path(city_dir) / "ground" / "poses.csv"
    if not p.exists():
        return []
    rows = []
    with p.open(newline="") as f:
        for r in csv.DictReader(f):
            for k in ("easting", "northing", "z", "yaw_rad"):
                r[k] = float(r[k])
            rows.append(r)
    return rows


def split_trajectories(
    trajectories: Sequence[str], test_trajectories: Sequence[str] | None, test_fraction: float
) -> tuple[list[str], list[str]]:
    """(train, test) trajectory names. Explicit ``test_trajectories`` win (names, or ``city:name``
    already resolved by the caller); otherwise the last ``ceil(test_fraction * n)`` by sorted name,
    at least one when there are two or more trajectories."""
    trajs = sorted(set(trajectories))
    if test_trajectories is not None:
        test = [t for t in trajs if t in set(test_trajectories)]
    else:
        k = math.ceil(test_fraction * len(trajs)) if len(trajs) >= 2 else 0
        test = trajs[len(trajs) - k :] if k else []
    train = [t for t in trajs if t not in set(test)]
    return train, test


def _rel(seq: str, name: str) -> str:
    return f"umd/{seq}/{SUBMAP_DIR}/{name}.bin"


def _aerial_jobs(city_dir: Path, name: str, out_dir: Path, cfg: DatasetConfig, result: CityResult
                 ) -> Iterator[dict]:
    from indexer.crs import utm_zone_label
    from indexer.tiling import TilingReport, iter_tiles, tile_id

    info = read_city_json(city_dir)
    epsg = int(info.get("utm_epsg") or info.get("epsg") or 32611)  # the UTM zone the tiles are cut in
    files = sorted((city_dir / "als").glob("*.la[sz]"))
    report = TilingReport()
    zone = utm_zone_label(epsg)
    seq = f"{name}_aerial"
    for sm in iter_tiles(
        files, utm_epsg=epsg, stride=cfg.stride, tile_size=cfg.tile_size, min_points=cfg.min_points,
        policy=cfg.edge_policy, report=report,
    ):
        tid = tile_id(name, zone, sm.center[0], sm.center[1])
        yield {
            "xyz": sm.points, "classification": sm.classification, "center": sm.center, "id": tid,
            "ground": cfg.als_ground_method, "n_points": cfg.n_points, "tile_size": cfg.tile_size,
            "min_points": cfg.min_points, "out_path": str(out_dir / _rel(seq, tid)),
            "rel_path": _rel(seq, tid), "easting": float(sm.center[0]), "northing": float(sm.center[1]),
            "kind": "aerial", "city": name,
        }
    for s in report.skipped:
        result.skipped_aerial.append({"id": tile_id(name, zone, *s.center), "reason": s.reason})


def _ground_jobs(city_dir: Path, name: str, out_dir: Path, cfg: DatasetConfig, trajs: set[str]
                 ) -> Iterator[dict]:
    from indexer.io import read_point_cloud

    for i, r in enumerate(read_poses(city_dir)):
        if r["trajectory"] not in trajs or i % cfg.scan_step:
            continue
        # ``file`` is relative to the city folder (or to ground/); fall back to ground/<traj>/<name>.
        cands = [city_dir / r["file"], city_dir / "ground" / r["file"],
                 city_dir / "ground" / r["trajectory"] / Path(r["file"]).name]
        path = next((c for c in cands if c.exists()), cands[0])
        xyz = read_point_cloud(path).xyz
        if cfg.rotate_to_enu:
            c, s = math.cos(r["yaw_rad"]), math.sin(r["yaw_rad"])
            xyz = np.column_stack([c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1], xyz[:, 2]])
        seq = f"{name}_ground_{r['trajectory']}"
        sid = str(r["scan_id"])
        yield {
            "xyz": xyz, "center": (0.0, 0.0), "id": f"{name}/{sid}", "ground": cfg.ground_method,
            "sensor_z": 0.0, "crop_half_size": cfg.effective_ground_half_size, "n_points": cfg.n_points,
            "tile_size": cfg.tile_size, "min_points": cfg.min_points,
            "out_path": str(out_dir / _rel(seq, sid)), "rel_path": _rel(seq, sid),
            "easting": r["easting"], "northing": r["northing"], "kind": "ground", "city": name,
            "trajectory": r["trajectory"],
        }


def _process_city(
    city_dir: Path, out_dir: Path, cfg: DatasetConfig, trajs: set[str], *, aerial: bool = True
) -> CityResult:
    name = city_dir.name
    result = CityResult(name=name, seed=read_city_json(city_dir).get("seed"))

    def on_result(job: dict, res: dict) -> None:
        if "skipped" in res:
            lst = result.skipped_aerial if job["kind"] == "aerial" else result.skipped_ground
            lst.append({"id": job["id"], "reason": res["skipped"]})
            return
        entry = WrittenSubmap(
            rel_path=job["rel_path"], northing=job["northing"], easting=job["easting"], city=name,
            kind=job["kind"], trajectory=job.get("trajectory", ""), n_real=res["n_real"],
            n_nonground=res["n_nonground"], ground_z=res["ground_z"],
        )
        (result.aerial if job["kind"] == "aerial" else result.ground).append(entry)

    if aerial:
        _run_jobs(_aerial_jobs(city_dir, name, out_dir, cfg, result), cfg.workers, on_result)
    try:
        _run_jobs(_ground_jobs(city_dir, name, out_dir, cfg, trajs), cfg.workers, on_result)
    except InvalidPointCloud as exc:
        raise InvalidPointCloud(f"{name}: {exc}") from None
    result.aerial.sort(key=lambda e: (e.northing, e.easting))
    result.ground.sort(key=lambda e: e.rel_path)
    return result


def _write_sequence_csvs(out_dir: Path, entries: list[WrittenSubmap]) -> None:
    by_seq: dict[str, list[WrittenSubmap]] = {}
    for e in entries:
        by_seq.setdefault(e.rel_path.split("/")[1], []).append(e)
    for seq, es in by_seq.items():
        d = out_dir / "umd" / seq
        d.mkdir(parents=True, exist_ok=True)
        with (d / f"{SUBMAP_DIR}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["file", "northing", "easting"])
            for e in es:
                w.writerow([e.rel_path, f"{e.northing:.3f}", f"{e.easting:.3f}"])
        with (d / "meta.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["file", "northing", "easting", "n_real", "n_nonground", "ground_z"])
            for e in es:
                w.writerow([e.rel_path, f"{e.northing:.3f}", f"{e.easting:.3f}", e.n_real, e.n_nonground,
                            f"{e.ground_z:.3f}"])


# ---------------------------------------------------------------------------------------- catalogues


def training_catalog(
    entries: list[WrittenSubmap], positive_radius: float, negative_radius: float, *, write_negatives: bool = True
) -> dict[int, dict]:
    """PointNetVLAD/CS-Campus3D training catalogue over ``entries`` (aerial first, then ground)."""
    xy = np.array([[e.northing, e.easting] for e in entries], dtype=np.float64).reshape(-1, 2)
    cities = np.array([e.city for e in entries])
    catalog: dict[int, dict] = {}
    all_idx = np.arange(len(entries))
    for city in np.unique(cities):
        idx = all_idx[cities == city]
        tree = cKDTree(xy[idx])
        for i in idx:
            near_pos = idx[tree.query_ball_point(xy[i], positive_radius)]
            d = np.linalg.norm(xy[near_pos] - xy[i], axis=1)
            pos = np.sort(near_pos[(d < positive_radius) & (near_pos != i)])
            item = {"query": entries[i].rel_path, "northing": entries[i].northing, "easting": entries[i].easting,
                    "positives": pos.tolist()}
            if write_negatives:
                non_neg = idx[tree.query_ball_point(xy[i], negative_radius)]
                d = np.linalg.norm(xy[non_neg] - xy[i], axis=1)
                non_neg = non_neg[d < negative_radius]
                item["negatives"] = np.setdiff1d(all_idx, non_neg, assume_unique=True).tolist()
            catalog[int(i)] = item
    return dict(sorted(catalog.items()))


def evaluation_catalogs(
    sets: list[tuple[list[WrittenSubmap], list[WrittenSubmap]]], positive_radius: float
) -> tuple[list[dict[int, dict]], list[dict[int, dict]]]:
    """(databases, query sets) for evaluation sets ``[(aerial database, ground queries), ...]``."""
    databases: list[dict[int, dict]] = []
    queries: list[dict[int, dict]] = []
    for db, _ in sets:
        databases.append({i: {"query": e.rel_path, "northing": e.northing, "easting": e.easting}
                          for i, e in enumerate(db)})
    for k, (db, qs) in enumerate(sets):
        dxy = np.array([[e.northing, e.easting] for e in db], dtype=np.float64).reshape(-1, 2)
        tree = cKDTree(dxy) if len(dxy) else None
        qcat: dict[int, dict] = {}
        for i, q in enumerate(qs):
            item: dict = {"query": q.rel_path, "northing": q.northing, "easting": q.easting}
            for m in range(len(sets)):
                item[m] = []
            if tree is not None:
                cand = np.asarray(tree.query_ball_point([q.northing, q.easting], positive_radius), dtype=np.int64)
                d = np.linalg.norm(dxy[cand] - [q.northing, q.easting], axis=1) if len(cand) else np.zeros(0)
                item[k] = np.sort(cand[d < positive_radius]).tolist()
            qcat[i] = item
        queries.append(qcat)
    return databases, queries


def _dump(obj: object, path: Path) -> None:
    with path.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)


# ------------------------------------------------------------------------------------------- builder


def build_dataset(
    city_dirs_train: Sequence[str | Path],
    city_dirs_test: Sequence[str | Path],
    out_dir: str | Path,
    config: DatasetConfig | None = None,
) -> dict:
    """Build a CS-Campus3D-layout data set in ``out_dir``; returns the ``build.json`` summary.

    city_dirs_train: cities whose aerial submaps and training trajectories form the training set and whose
    test trajectories (``config.test_trajectories``, by default the last ``config.test_fraction`` of each
    city's sorted trajectories) form within-city evaluation sets. city_dirs_test: held-out cities (other
    seeds), each a whole evaluation set. ``config``: the :class:`DatasetConfig` (None: the defaults), recorded
    in ``build.json``. The city folders are checked before ``out_dir`` is created.
    """
    cfg = DatasetConfig() if config is None else config
    train_dirs = [Path(d) for d in city_dirs_train]
    test_dirs = [Path(d) for d in city_dirs_test]
    _check_city_dirs(train_dirs + test_dirs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_results, test_results, splits = _process_cities(train_dirs, test_dirs, out, cfg)

    # Training catalogue: all aerial submaps of the train cities, then their training ground submaps.
    train_aerial = [e for r in train_results for e in r.aerial]
    train_ground = [e for r in train_results for e in r.ground if e.trajectory in splits[r.name]["train"]]
    train_entries = train_aerial + train_ground
    _dump(training_catalog(train_entries, cfg.positive_radius, cfg.effective_negative_radius,
                           write_negatives=cfg.write_negatives), out / TRAIN_PICKLE)
    eval_sets = _evaluation_sets(train_results, test_results, splits)
    databases, queries = evaluation_catalogs([(db, qs) for _, db, qs in eval_sets], cfg.positive_radius)
    _dump(databases, out / EVAL_DATABASE_PICKLE)
    _dump(queries, out / EVAL_QUERY_PICKLE)
    _write_sequence_csvs(out, [e for r in train_results + test_results for e in r.aerial + r.ground])

    training = {"aerial": len(train_aerial), "ground": len(train_ground), "total": len(train_entries)}
    return _write_summary(out, cfg.params(), train_results, test_results, splits, training, eval_sets, queries)


def _write_summary(
    out: Path, params: dict, train_results: list[CityResult], test_results: list[CityResult],
    splits: dict[str, dict[str, list[str]]], training: dict[str, int],
    eval_sets: list[tuple[str, list[WrittenSubmap], list[WrittenSubmap]]], queries: list[dict[int, dict]],
) -> dict:
    """Write ``out/build.json`` (parameters, per-city counts, training counts, evaluation sets); returns it."""
    summary = {
        "format": "CS-Campus3D (PointNetVLAD pickles, float64 4096x3 .bin)",
        "params": params,
        "cities": {**{r.name: _city_summary(r, "train", splits) for r in train_results},
                   **{r.name: _city_summary(r, "test", splits) for r in test_results}},
        "training": training,
        "evaluation_sets": [
            {"index": k, "name": n, "database": len(db), "queries": len(qs),
             "queries_with_positive": sum(1 for q in queries[k].values() if q[k])}
            for k, (n, db, qs) in enumerate(eval_sets)
        ],
        "files": {"training": TRAIN_PICKLE, "database": EVAL_DATABASE_PICKLE, "queries": EVAL_QUERY_PICKLE},
    }
    (out / BUILD_JSON).write_text(json.dumps(summary, indent=2, default=_json_default))
    return summary


def _check_city_dirs(dirs: list[Path]) -> None:
    """Raise :class:`InvalidPointCloud` unless the city folder names are unique and each has ``als/``."""
    names = [d.name for d in dirs]
    if len(set(names)) != len(names):
        raise InvalidPointCloud(f"city directory names must be unique, got {names}")
    for d in dirs:
        if not (d / "als").is_dir():
            raise InvalidPointCloud(f"{d}: not a synthetic city (no als/ folder)")


def _explicit_test_trajectories(city: str, test_trajectories: Sequence[str] | None) -> list[str] | None:
    """The ``test_trajectories`` names that apply to ``city`` (``city:name`` or bare ``name``); None if unset."""
    if test_trajectories is None:
        return None
    return [t.split(":", 1)[1] if ":" in t else t for t in test_trajectories
            if ":" not in t or t.split(":", 1)[0] == city]


def _process_cities(
    train_dirs: list[Path], test_dirs: list[Path], out: Path, cfg: DatasetConfig
) -> tuple[list[CityResult], list[CityResult], dict[str, dict[str, list[str]]]]:
    """Preprocess the train cities (trajectories split train/test) then the held-out cities (all test);
    returns (train results, test results, ``{city: {"train": [...], "test": [...]}}``)."""
    train_results: list[CityResult] = []
    splits: dict[str, dict[str, list[str]]] = {}
    for d in train_dirs:
        trajs = [r["trajectory"] for r in read_poses(d)]
        tr, te = split_trajectories(trajs, _explicit_test_trajectories(d.name, cfg.test_trajectories),
                                    cfg.test_fraction)
        splits[d.name] = {"train": tr, "test": te}
        train_results.append(_process_city(d, out, cfg, set(tr) | set(te)))
    test_results = []
    for d in test_dirs:
        trajs = sorted({r["trajectory"] for r in read_poses(d)})
        splits[d.name] = {"train": [], "test": trajs}
        test_results.append(_process_city(d, out, cfg, set(trajs)))
    return train_results, test_results, splits


def _evaluation_sets(
    train_results: list[CityResult], test_results: list[CityResult], splits: dict[str, dict[str, list[str]]]
) -> list[tuple[str, list[WrittenSubmap], list[WrittenSubmap]]]:
    """``[(name, aerial database, ground queries), ...]``: within-city test trajectories, then held-out cities."""
    eval_sets: list[tuple[str, list[WrittenSubmap], list[WrittenSubmap]]] = []
    for r in train_results:
        qs = [e for e in r.ground if e.trajectory in splits[r.name]["test"]]
        if qs:
            eval_sets.append((f"{r.name} (within-city: {', '.join(splits[r.name]['test'])})", r.aerial, qs))
    for r in test_results:
        eval_sets.append((f"{r.name} (held-out city)", r.aerial, r.ground))
    return eval_sets


def _city_summary(r: CityResult, role: str, splits: dict[str, dict[str, list[str]]]) -> dict:
    """One city's entry in ``build.json``: role, seed, counts, the first 200 skips and its split."""
    return {
        "role": role, "seed": r.seed, "aerial": len(r.aerial), "ground": len(r.ground),
        "skipped_aerial": len(r.skipped_aerial), "skipped_ground": len(r.skipped_ground),
        "skipped": (r.skipped_aerial + r.skipped_ground)[:200], "split": splits[r.name],
    }


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, WrittenSubmap):
        return asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
