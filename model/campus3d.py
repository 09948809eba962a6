"""The CS-Campus3D on-disk layout — its one definition — and its reader (the real CS-Campus3D and
``agloc dataset`` output alike).

The writer is :mod:`synth.dataset` (``agloc dataset``: synthetic cities → this layout); it takes the
file names below from this module. Layout (PointNetVLAD-style, as read by CrossLoc3D's
``datasets/umd.py``; ``root`` plays the role of ``benchmark_datasets/``)::

    root/training_queries_umd_4096.pickle  {i: {"query": rel_path, "northing", "easting",
                                               "positives": [i...], "negatives": [i...] (optional)}}
    root/umd_evaluation_database.pickle    [ {i: {"query", "northing", "easting"}}, ... ]     one dict per database
    root/umd_evaluation_query.pickle       [ {i: {"query", "northing", "easting", m: [idx in database m]}}, ... ]
    root/<rel_path>                        float64 (4096, 3) raw ``.bin``, C order, coordinates in [-1, 1]

*Submap* is the data set's (and the paper's) word for one sample: an aerial submap is a preprocessed ALS tile, a
ground submap a preprocessed ground scan, each 4096 points in [-1, 1]. The word stays here, in the writer
(:mod:`synth.dataset`) and in the network's input contract (:mod:`model.preprocess`) because it is the data set's
own term and names both kinds; the indexer, the store and the service call the 100 m square a *tile*
(``DEVELOPERS.md``, Vocabulary).

Northing / easting are metres (UTM). ``agloc dataset`` puts each submap at
``rel_path = umd/<seq>/umd_aerial_cloud_20m_100coverage_4096/<name>.bin`` (:data:`SUBMAP_DIR`, the
CS-Campus3D name, for ground sequences too) and also writes, for people and tools rather than this
reader::

    root/umd/<seq>/umd_aerial_cloud_20m_100coverage_4096.csv   file,northing,easting
    root/umd/<seq>/meta.csv                                    file,northing,easting,n_real,n_nonground,ground_z
    root/build.json                                            seeds, split, counts, skipped, parameters and
                                                               evaluation set names (read by train and eval)

Query sets may be lists instead of dicts (the original CS-Campus3D pickle); both are read. A record
whose path contains ``ground`` is a ground submap, any other an aerial one — this splits the training
catalogue into ``train_queries`` (ground) and ``train_database`` (aerial), for CS-Campus3D
(``umcp_lidar5_ground_umd_gps_*`` / ``umcp_lidar5_cloud_*``, ``umcp_aerial_*``) and agloc's
``<city>_ground_<traj>`` / ``<city>_aerial`` alike.

Evaluation sets: query set ``k`` is paired with database ``k`` (:attr:`Campus3D.eval_sets`); each
query's key ``m`` lists its positives in database ``m`` (empty where none);
``test_queries`` / ``test_database`` are set 0 (for CS-Campus3D: all ground queries against the
aerial database 0).

Security: these pickles are the user's own local files (a data set on disk), which is the only
thing this module unpickles; never pass it anything received over the network.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.contract import N_POINTS, POSITIVE_RADIUS_M
from model.errors import InvalidPointCloud

TRAIN_PICKLE = "training_queries_umd_4096.pickle"
EVAL_DATABASE_PICKLE = "umd_evaluation_database.pickle"
EVAL_QUERY_PICKLE = "umd_evaluation_query.pickle"
SUBMAP_DIR = "umd_aerial_cloud_20m_100coverage_4096"
"""Per-sequence folder of ``.bin`` files and stem of its CSV (the CS-Campus3D name)."""
BUILD_JSON = "build.json"


@dataclass
class SubmapRecord:
    """The reader's record of one data-set submap (the writer's is :class:`synth.dataset.WrittenSubmap`): path
    (absolute), northing / easting (m, UTM), and, for evaluation queries, the stored positives per database index
    (``{m: [db indices]}``)."""

    path: Path
    northing: float
    easting: float
    positives: dict[int, list[int]] = field(default_factory=dict)

    @property
    def is_ground(self) -> bool:
        """True for ground submaps (``ground`` in the path)."""
        return "ground" in self.path.as_posix()


@dataclass
class EvalSet:
    """Evaluation set ``index``: ``queries`` against ``database`` (lists of :class:`SubmapRecord`)."""

    index: int
    database: list[SubmapRecord]
    queries: list[SubmapRecord]

    def stored_positives(self) -> list[np.ndarray]:
        """Positives as stored in the query pickle (database indices, per query)."""
        return [np.asarray(q.positives.get(self.index, []), dtype=np.int64) for q in self.queries]


def _load_pickle(path: Path) -> object:
    # Local data-set files chosen by the user; see the module docstring.
    with path.open("rb") as f:
        return pickle.load(f)  # noqa: S301


def _items(obj: object) -> list[dict]:
    if isinstance(obj, dict):
        return [obj[k] for k in sorted(obj)]
    if isinstance(obj, list | tuple):
        return list(obj)
    raise InvalidPointCloud(f"unexpected catalogue structure: {type(obj).__name__}")


def _record(root: Path, item: dict) -> SubmapRecord:
    try:
        rel = item["query"]
        north, east = float(item["northing"]), float(item["easting"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidPointCloud(f"catalogue entry without query/northing/easting: {exc}") from None
    pos = {int(k): [int(i) for i in v] for k, v in item.items() if isinstance(k, int | np.integer)}
    return SubmapRecord(path=root / rel, northing=north, easting=east, positives=pos)


class Campus3D:
    """A CS-Campus3D-layout data set under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InvalidPointCloud(f"{self.root}: no such data-set folder")
        self.train_queries: list[SubmapRecord] = []
        self.train_database: list[SubmapRecord] = []
        self.train_catalog: dict[int, dict] = {}
        tp = self.root / TRAIN_PICKLE
        if tp.exists():
            cat = _load_pickle(tp)
            self.train_catalog = cat if isinstance(cat, dict) else dict(enumerate(_items(cat)))
            for item in _items(self.train_catalog):
                rec = _record(self.root, item)
                (self.train_queries if rec.is_ground else self.train_database).append(rec)
        self.eval_sets: list[EvalSet] = []
        dp, qp = self.root / EVAL_DATABASE_PICKLE, self.root / EVAL_QUERY_PICKLE
        if dp.exists() and qp.exists():
            dbs = [[_record(self.root, it) for it in _items(d)] for d in _items(_load_pickle(dp))]
            qss = [[_record(self.root, it) for it in _items(q)] for q in _items(_load_pickle(qp))]
            for k, qs in enumerate(qss):
                if k < len(dbs):
                    self.eval_sets.append(EvalSet(index=k, database=dbs[k], queries=qs))
        if not tp.exists() and not self.eval_sets:
            raise InvalidPointCloud(f"{self.root}: no {TRAIN_PICKLE} nor evaluation pickles found")
        first = self.eval_sets[0] if self.eval_sets else EvalSet(0, [], [])
        self.test_queries: list[SubmapRecord] = first.queries
        self.test_database: list[SubmapRecord] = first.database

    @staticmethod
    def load(rec: SubmapRecord | str | Path, n_points: int = N_POINTS) -> np.ndarray:
        """(n_points, 3) float32 points of a ``.bin`` submap (float64 on disk)."""
        path = rec.path if isinstance(rec, SubmapRecord) else Path(rec)
        try:
            raw = np.fromfile(path, dtype=np.float64)
        except OSError as exc:
            raise InvalidPointCloud(f"{path}: cannot read submap ({exc})") from None
        if raw.size != n_points * 3:
            raise InvalidPointCloud(f"{path}: {raw.size} float64 values, expected {n_points} x 3")
        return raw.reshape(n_points, 3).astype(np.float32)

    @staticmethod
    def positives(
        queries: Sequence[SubmapRecord], database: Sequence[SubmapRecord], radius: float = POSITIVE_RADIUS_M
    ) -> list[np.ndarray]:
        """Per query, the database indices whose centre is closer than ``radius`` metres (sorted int64)."""
        from scipy.spatial import cKDTree

        if not database:
            return [np.zeros(0, dtype=np.int64) for _ in queries]
        dxy = np.array([[r.northing, r.easting] for r in database], dtype=np.float64)
        tree = cKDTree(dxy)
        out = []
        for q in queries:
            qxy = np.array([q.northing, q.easting])
            cand = np.asarray(tree.query_ball_point(qxy, radius), dtype=np.int64)
            if len(cand):
                cand = cand[np.linalg.norm(dxy[cand] - qxy, axis=1) < radius]
            out.append(np.sort(cand))
        return out


def read_build(root: str | Path) -> dict[str, Any]:
    """:data:`BUILD_JSON` of an ``agloc dataset`` output (``{}`` when absent, e.g. the real CS-Campus3D)."""
    p = Path(root) / BUILD_JSON
    return json.loads(p.read_text()) if p.is_file() else {}
