"""Evaluation (``agloc eval``): retrieval metrics before and after re-ranking, figures, calibration.

For one evaluation set of a CS-Campus3D-layout data set (queries = ground submaps, database = the
city's aerial submaps) and one embedder (a trained model or the hand-crafted baseline):

* queries are rotated about z by seeded random yaws (``rotate_queries``; "unknown heading": the
  service receives scans in the sensor frame) or left in the data set's east/north frame ("aligned");
  with ``yaw_tta`` = R > 1 (or a model that needs rotations) each query is then embedded under R rotations,
  each tile scored by the rotation closest to it in the initial ranking and the pipeline's search, the
  best-matching one kept for the re-rankers, against the database it is evaluated on
  (:func:`model.pipeline.embed_rotations`, :func:`model.pipeline.pick_rotation`, :func:`cosine_distances`:
  what ``/localize?yaw_tta=R`` runs);
* rankings: ``initial`` (cosine), ``er_single`` (single-query ER, S = {q} ∪ D on the database graph:
  :class:`model.pipeline.Pipeline` over an :class:`model.pipeline.InMemoryDatabase`, the code
  ``/localize`` runs: the ``shortlist`` = 100 nearest by cosine re-ranked by d_final, the rest
  after them in the initial order), ``er_joint`` (joint ER over all test queries, S = Q ∪ D, computed
  from scratch at its own k, ``joint_k``: what the paper and the batch endpoint do) and the baselines ``kr`` (k-reciprocal, k1 20, k2 6, lambda 0.3), ``alpha_qe`` (k 2, alpha 3),
  ``superglobal`` (M 400, K 9, beta 0.15) and ``ecn`` (t 3, q 8); and, for a network that reads the polar
  occupancy queried under rotations, ``visibility``: the pipeline without a re-ranker, a query that saw only part
  of the circle scored on the sectors it saw (:func:`model.pipeline.rescore_visible`);
* metrics (:mod:`model.metrics`): AR@1, AR@5, AR@10, AR@25, AR@1% and mAP with true matches within
  100 m, AR@1 within 25 m and 50 m, the AR@N curve N = 1..25;
* the position estimate (the pipeline's estimate stage on the shortlist re-ranked by the pipeline's
  ``rerank``: single-query ER unless the config or the model card's ``calibration.rerank`` names another of
  :data:`model.pipeline.RERANKERS`) and its error; :func:`model.estimate.calibrate_radius` gives the 90 %
  radius;
* the out-of-area test (the pipeline's :func:`model.estimate.density_ratio` of each query's cosine
  search against the database graph): its threshold ``max_density_ratio`` is the
  :data:`model.estimate.AREA_TEST_KEEP` quantile of the ratio of held-out queries whose rank-1
  (pipeline) answer is correct; every confidence reported after calibration is capped by it
  (:func:`model.estimate.area_capped`), as the service does;
* figures: the AR@N curves of every ranking, and recall maps (query positions coloured by the rank of
  their first true match: 1, ≤5, ≤10, ≤15, ≤20, ≤25, >25) for initial vs ER, as the paper's figures.

:func:`run_full_eval` is the CLI (what it measures: an :class:`EvalConfig`, recorded in results.json; threads
and device are run controls): k (single-query ER's, and apart from it joint ER's) chosen on the sets ``er_k_on`` names (validation sets of any data sets,
``agloc eval --er-k auto --er-k-on DATA:SET ...``), else on the within-city set (never the held-out city), the
held-out city as the headline (unknown heading, and aligned with ``both``), the hand-crafted embedder
on the same queries, the within-city set(s), the out-of-area tests (:func:`out_of_area_split`: the
held-out city with half of its database indexed, scans from the other half; and, with the within-city
sets, held-out scans against a training city's database), results.json + PNGs, and optionally the
model card.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from model.campus3d import Campus3D, read_build
from model.contract import POSITIVE_RADIUS_M
from model.estimate import (
    AREA_TEST_KEEP,
    DEFAULT_DENSITY_K,
    DEFAULT_LOW_CONFIDENCE,
    DEFAULT_SEPARATION_REF,
    DEFAULT_TOP_N,
    Estimate,
    area_capped,
    calibrate_radius,
    coverage_of,
    coverage_quantile,
    density_ratio,
    fuse_position,
)
from model.metrics import mean_average_precision, positives_within, ranking_from_distances, recall_at_n
from model.pipeline import (
    MAX_YAW_TTA,
    RERANK_ER,
    RERANK_NONE,
    RERANKERS,
    Candidates,
    InMemoryDatabase,
    Pipeline,
    Query,
    QueryConfig,
    embed_rotations,
    pick_rotation,
    query_rotations,
)
from model.rerank.er import DEFAULT_K_MAX
from model.runtime import threads as thread_scope

SHORTLIST: int = QueryConfig.shortlist
"""Rows re-ranked by single-query ER (the pipeline's :attr:`model.pipeline.QueryConfig.shortlist`)."""

Answer = tuple[Candidates, Estimate | None]
"""One query's answer from :meth:`model.pipeline.Pipeline.locate`: its shortlist and estimate."""

BASELINES: dict[str, dict[str, float]] = {
    "kr": {"k1": 20, "k2": 6, "lambda_value": 0.3},
    "alpha_qe": {"k": 2, "alpha": 3.0},
    "superglobal": {"m": 400, "k": 9, "beta": 0.15},
    "ecn": {"t": 3, "q": 8},
}
LABELS: dict[str, str] = {
    "initial": "initial (cosine)",
    "er_single": "ER single-query (S={q}∪D, /localize)",
    "er_joint": "ER joint (S=Q∪D, paper / batch)",
    "kr": "k-reciprocal",
    "alpha_qe": "alpha-QE",
    "superglobal": "SuperGlobal",
    "ecn": "ECN",
    "visibility": "partial views (cosine, visible sectors)",
}
RANK_BINS: tuple[int, ...] = (1, 5, 10, 15, 20, 25)
OUTSIDE_MARGIN_M: float = 150.0
"""In :func:`out_of_area_split`, a scan lies outside the indexed half when every indexed tile centre is
farther than this (m); scans with a true match (< 100 m) are in area, those in between are left out."""

EVAL_CONFIG_FORMAT: str = "agloc-eval-config-v1"
"""``results.json``'s ``config`` block is ``{"format": EVAL_CONFIG_FORMAT, **EvalConfig}``; the version is bumped
when a field changes meaning."""

EVAL_SET_ALIASES: dict[str, str] = {"held-out": "heldout", "test": "heldout"}
"""Other spellings :func:`resolve_eval_set` accepts for ``heldout``."""


class EvalConfig(BaseModel):
    """What one ``agloc eval`` measures (its options; :func:`run_full_eval`): the held-out set, ER's ``k``, the
    query headings, the compared embedders and rankings, the out-of-area geometry, and whether the model card
    is written. How a call runs is not part of it: ``threads`` (CPU threads) and ``device`` (the embedding
    device) are :func:`run_full_eval`'s keyword arguments, as for :func:`model.train.train`; neither changes
    the rankings (issue 13: bit-identical across thread counts), and ``results.json`` records both beside the
    config (``run``). Checks that need the data set (that an index names a set, that ``er_k="auto"`` finds
    a within-city set) are :func:`run_full_eval`'s, before it writes anything."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    eval_set: Literal["heldout", "within"] | Annotated[int, Field(ge=0)] = Field(
        "heldout", description="the headline set: 'heldout' (the first set named held-out, else the last), "
        "'within' (the first within-city set) or a set index (a digit string is read as one)")
    er_k: Literal["auto"] | Annotated[int, Field(ge=1)] = Field(
        "auto", description="ER neighbourhood size k (database submaps), or 'auto': the best of er_k_grid on the "
        "sets of er_k_on, else on the first within-city set (never the held-out city)")
    er_k_grid: tuple[Annotated[int, Field(ge=1)], ...] = Field(
        (5, 10, 20, 30), min_length=1, description="candidate k for er_k='auto' (database submaps; a "
        "comma-separated string is accepted)")
    er_k_joint: Annotated[int, Field(ge=1)] | None = Field(
        None, description="ER's k of joint ER (the batch endpoint, recorded as calibration.joint_er_k with "
        "write_card); None: chosen apart from er_k on the same sets with er_k='auto', else er_k")
    er_k_on: tuple[str, ...] = Field(
        (), description="with er_k='auto': the validation sets that choose k, each 'DATA[:SET]' (a data-set root, "
        "then a set index, 'heldout' or 'within'; default 'heldout'), scored by the mean of select_k's criterion "
        "over them; empty: the first within-city set of the evaluated data set")
    rotate: bool = Field(True, description="queries rotated about z by seeded random yaws (unknown heading); "
                         "False: left in the data set's east/north frame (aligned)")
    both: bool = Field(False, description="the held-out set with unknown heading and aligned (the k choice and "
                       "the within-city runs keep `rotate`)")
    seed: int = Field(0, ge=0, description="seed of the query yaws")
    yaw_tta: int = Field(1, ge=1, le=MAX_YAW_TTA, description="heading test-time augmentation: each query embedded "
                         "under this many rotations about z, the best-matching kept (1 = off; /localize?yaw_tta)")
    baselines: bool = Field(True, description="also rank with k-reciprocal, alpha-QE, SuperGlobal and ECN")
    handcrafted: bool = Field(True, description="also evaluate the hand-crafted embedder on the held-out queries")
    also_within: bool = Field(False, description="also evaluate the within-city set(s), and the out-of-area test "
                              "of held-out scans against the first one's database")
    outside_margin_m: float = Field(OUTSIDE_MARGIN_M, gt=0, description="out-of-area split (m): a scan is outside "
                                    "the indexed half when every indexed submap centre is farther than this")
    write_card: bool = Field(False, description="write the metrics and the calibration into the model's JSON card")
    rerank: Literal[RERANKERS] | None = Field(  # type: ignore[valid-type]
        None, description="the pipeline's re-ranker, whose answers give the position estimate, its calibration and "
        "the out-of-area test (what /localize runs; recorded as calibration.rerank with write_card); None: the "
        "model card's calibration.rerank, else er")

    @field_validator("eval_set", mode="before")
    @classmethod
    def _eval_set_spelling(cls, v: Any) -> Any:
        """The other spellings of ``heldout``; a digit string as an index."""
        if isinstance(v, str):
            v = EVAL_SET_ALIASES.get(v, v)
            return int(v) if v.isdigit() else v
        return v

    @field_validator("eval_set", "er_k", mode="wrap")
    @classmethod
    def _one_message(cls, v: Any, handler: ValidatorFunctionWrapHandler, info: ValidationInfo) -> Any:
        """One error per field for the word-or-number fields (not one per member of the union)."""
        try:
            return handler(v)
        except ValidationError:
            want = "'heldout', 'within' or a set index >= 0" if info.field_name == "eval_set" else \
                "'auto' or an integer >= 1"
            raise PydanticCustomError("word_or_number", "must be {want}, got {got}",
                                      {"want": want, "got": repr(v)}) from None

    @field_validator("er_k_grid", mode="before")
    @classmethod
    def _grid_from_text(cls, v: Any) -> Any:
        """Accept ``"5,10,20"`` (the CLI's spelling) as well as a sequence."""
        return [x.strip() for x in v.split(",") if x.strip()] if isinstance(v, str) else v

    @model_validator(mode="after")
    def _k_sets_need_auto(self) -> EvalConfig:
        """``er_k_on`` names the sets that choose k, so it goes with ``er_k='auto'`` only."""
        if self.er_k_on and self.er_k != "auto":
            raise ValueError("the sets that choose ER's k (er_k_on, --er-k-on) need er_k 'auto' (--er-k auto)")
        return self

    def recorded(self) -> dict[str, Any]:
        """The ``config`` block of ``results.json``: ``{"format": EVAL_CONFIG_FORMAT, **fields}`` (JSON types)."""
        return {"format": EVAL_CONFIG_FORMAT, **self.model_dump(mode="json")}

    @classmethod
    def from_recorded(cls, block: dict[str, Any]) -> EvalConfig:
        """The config of a ``results.json`` ``config`` block (``ValueError`` on another format version)."""
        d = dict(block)
        if d.pop("format", None) != EVAL_CONFIG_FORMAT:
            raise ValueError(f"not an {EVAL_CONFIG_FORMAT} block")
        return cls.model_validate(d)


# ------------------------------------------------------------------------------------ data sets


def set_names(root: str | Path, n_sets: int) -> list[str]:
    """Names of the evaluation sets (``build.json``; else ``set <k>``)."""
    names = {s["index"]: s.get("name", "") for s in read_build(root).get("evaluation_sets", [])}
    return [names.get(k, f"set {k}") for k in range(n_sets)]


def resolve_eval_set(root: str | Path, which: str | int, n_sets: int) -> int:
    """``"heldout"`` (the first set named held-out, else the last), ``"within"`` (the first within-city
    set, else 0) or an index."""
    names = set_names(root, n_sets)
    if isinstance(which, int) or str(which).isdigit():
        k = int(which)
        if not 0 <= k < n_sets:
            raise ValueError(f"evaluation set {k} does not exist ({n_sets} sets)")
        return k
    if which in ("heldout", "held-out", "test"):
        hits = [k for k, n in enumerate(names) if "held-out" in n]
        return hits[0] if hits else n_sets - 1
    if which == "within":
        hits = [k for k, n in enumerate(names) if "within-city" in n]
        return hits[0] if hits else 0
    raise ValueError(f"unknown evaluation set {which!r} (heldout, within or an index)")


@dataclass
class EvalSetData:
    """Points and centres (easting, northing; metres) of one evaluation set."""

    index: int
    name: str
    queries: np.ndarray
    database: np.ndarray
    q_xy: np.ndarray
    d_xy: np.ndarray
    root: str = ""

    @property
    def key(self) -> tuple[str, int]:
        """``(data-set root, set index)``: what the evaluation's caches key this set's results by."""
        return (self.root, self.index)


def load_eval_set(ds: Campus3D, index: int, name: str = "") -> EvalSetData:
    """Read every query and database submap of set ``index``."""
    es = ds.eval_sets[index]
    q = np.stack([Campus3D.load(r) for r in es.queries]) if es.queries else np.zeros((0, 4096, 3), np.float32)
    d = np.stack([Campus3D.load(r) for r in es.database]) if es.database else np.zeros((0, 4096, 3), np.float32)
    q_xy = np.array([[r.easting, r.northing] for r in es.queries], np.float64).reshape(-1, 2)
    d_xy = np.array([[r.easting, r.northing] for r in es.database], np.float64).reshape(-1, 2)
    return EvalSetData(index, name, q, d, q_xy, d_xy, str(ds.root))


def _normalise(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


# ---------------------------------------------------------------------------------- rankings


def cosine_distances(fq: np.ndarray, fd: np.ndarray, turns: np.ndarray | None = None) -> np.ndarray:
    """``(Q, M)`` cosine distances of normalised ``fq (Q, C)`` to ``fd (M, C)``; with ``turns (Q, R, C)`` (the
    queries' rotations) each row's distance to the best of them, as :func:`model.pipeline.search` scores it."""
    if turns is None or turns.shape[1] <= 1:
        return 1.0 - fq @ fd.T
    q, r, c = turns.shape
    return 1.0 - (turns.reshape(q * r, c) @ fd.T).reshape(q, r, -1).max(axis=1)


@dataclass(frozen=True)
class PartialViews:
    """What the pipeline's partial-view stage (:func:`model.pipeline.rescore_visible`) reads in memory: the
    ``embedder`` (one that reads the polar occupancy), the queries' preprocessed ``points (Q, N, 3)`` as the
    pipeline embedded them and the database's ``occupancy (M, C, rings, sectors)`` bool."""

    embedder: Any
    points: np.ndarray
    occupancy: np.ndarray


def single_query_answers(fq: np.ndarray, fd: np.ndarray, k: int, shortlist: int = SHORTLIST, graph: Any = None,
                         centers: np.ndarray | None = None, rerank: str = RERANK_ER,
                         turns: np.ndarray | None = None, views: PartialViews | None = None) -> list[Answer]:
    """The pipeline's single-query answers (what ``/localize`` runs; ``rerank`` one of
    :data:`model.pipeline.RERANKERS`, default ER) of ``fq (Q, C)`` (and their rotations ``turns``, when the
    queries were embedded under several) against the in-memory database ``fd (M, C)`` (centres ``(M, 2)``
    metres; None: estimates at the origin); with ``views``, partial views scored on what they saw."""
    from model.rerank import build_database_graph

    fq, fd = _normalise(fq), _normalise(fd)
    if graph is None:
        graph = build_database_graph(fd, k_max=max(DEFAULT_K_MAX, int(k)), k_default=int(k))
    db = InMemoryDatabase(fd, centers, graph, occupancy=None if views is None else views.occupancy)
    pipe = Pipeline(db, None if views is None else views.embedder,
                    config=QueryConfig(top_k=1, er_k=int(k), rerank=rerank, shortlist=int(shortlist)))
    # in memory there is nothing to register: a query's xyz is never read, its points are the preprocessed cloud
    queries = None if views is None else [Query(xyz=p, points=p) for p in views.points]
    return pipe.locate(fq if turns is None or turns.shape[1] <= 1 else turns, pipe.resolve(), queries=queries)


def answers_distances(answers: list[Answer], n_database: int) -> np.ndarray:
    """``(Q, M)`` distances of pipeline answers: each shortlist row its re-ranked distance, every other
    row ``10 + cosine distance`` (after the shortlist, initial order)."""
    out = np.full((len(answers), n_database), 11.0, np.float32)
    for i, (cand, _) in enumerate(answers):
        if cand.sims is not None:
            out[i] = (11.0 - cand.sims).astype(np.float32)
        out[i, cand.rows] = cand.distance
    return out


def er_single_distances(fq: np.ndarray, fd: np.ndarray, k: int, shortlist: int = SHORTLIST,
                        graph: Any = None) -> np.ndarray:
    """``(Q, M)`` distances of single-query ER (:func:`single_query_answers`, :func:`answers_distances`)."""
    return answers_distances(single_query_answers(fq, fd, k, shortlist, graph), len(fd))


def method_distances(fq: np.ndarray, fd: np.ndarray, k: int, *, baselines: bool = True, shortlist: int = SHORTLIST,
                     graph: Any = None, centers: np.ndarray | None = None, rerank: str = RERANK_ER,
                     joint_k: int | None = None, turns: np.ndarray | None = None, views: PartialViews | None = None
                     ) -> tuple[dict[str, np.ndarray], dict[str, float], list[Answer]]:
    """``{method: (Q, M) distances}``, ``{method: seconds}`` for every ranking of the module docstring,
    and the pipeline's single-query answers under ``rerank`` (database centres ``centers (M, 2)`` metres).
    ``k``: ER's k of single-query ER; ``joint_k``: of joint ER (None: ``k``). With the queries' rotations
    ``turns`` the initial ranking and the pipeline's search score each row by the best rotation
    (:func:`cosine_distances`); the re-rankers use ``fq``, the rotation kept. With ``views`` (and ``turns``) also
    ``visibility``: the pipeline's answers without a re-ranker, partial views scored on what they saw."""
    from model.rerank import expanded_reciprocal

    fq, fd = _normalise(fq), _normalise(fd)
    dists: dict[str, np.ndarray] = {}
    secs: dict[str, float] = {}
    answers: list[Answer] = []

    def timed(name: str, fn: Any) -> None:
        t = time.time()
        dists[name] = np.asarray(fn(), np.float32)
        secs[name] = round(time.time() - t, 3)

    def single() -> np.ndarray:
        answers.extend(single_query_answers(fq, fd, k, shortlist, graph, centers, turns=turns))
        return answers_distances(answers, len(fd))

    timed("initial", lambda: cosine_distances(fq, fd, turns))
    timed("er_single", single)
    # ER entry 1 from scratch (the paper's protocol); the batch endpoint's joint stage
    # (model.pipeline.joint_distances, entry 2 on the graph) agrees to ~1e-7, which flips near-ties
    timed("er_joint", lambda: expanded_reciprocal(fq, fd, int(joint_k or k)))
    if baselines:
        from model.rerank import baselines as bl

        timed("kr", lambda: bl.k_reciprocal(fq, fd, **BASELINES["kr"]))
        timed("alpha_qe", lambda: bl.alpha_qe(fq, fd, **BASELINES["alpha_qe"]))
        timed("superglobal", lambda: bl.superglobal(fq, fd, **BASELINES["superglobal"]))
        timed("ecn", lambda: bl.ecn(fq, fd, **BASELINES["ecn"]))
    visible: list[Answer] = []

    def partial_views() -> np.ndarray:
        visible.extend(single_query_answers(fq, fd, k, shortlist, graph, centers, RERANK_NONE, turns, views))
        return answers_distances(visible, len(fd))

    if views is not None and turns is not None:
        timed("visibility", partial_views)
    if rerank == RERANK_NONE and visible:
        answers = visible
    elif rerank != RERANK_ER:
        answers = single_query_answers(fq, fd, k, shortlist, graph, centers, rerank, turns, views)
    return dists, secs, answers


def rank_metrics(dist: np.ndarray, q_xy: np.ndarray, d_xy: np.ndarray, n_max: int = 25) -> dict[str, Any]:
    """AR@1/5/10/25, AR@1%, mAP (100 m), AR@1 at 25 m and 50 m (fractions), the AR@N curve and the
    per-query rank of the first true match (0: beyond the database, -1: no true match)."""
    from model.metrics import first_hit_ranks

    pos = positives_within(q_xy, d_xy, POSITIVE_RADIUS_M)
    m = dist.shape[1]
    curve, r1pct = recall_at_n(dist, pos, n_max=n_max, n_database=m, is_distance=True)
    ranking = ranking_from_distances(dist)
    out: dict[str, Any] = {
        "AR@1": float(curve[0]), "AR@5": float(curve[4]), "AR@10": float(curve[9]), "AR@25": float(curve[24]),
        "AR@1%": r1pct, "mAP": mean_average_precision(dist, pos),
        "n_queries": int(sum(1 for p in pos if len(p))), "n_database": int(m),
        "chance_AR@1": chance_recall(pos, m, 1), "chance_AR@5": chance_recall(pos, m, 5),
        "curve": [float(x) for x in curve],
        "first_hit": first_hit_ranks(ranking, pos).tolist(),
    }
    for r in (25.0, 50.0):
        p = positives_within(q_xy, d_xy, r)
        f = first_hit_ranks(ranking[:, :1], p)
        out[f"AR@1_{int(r)}m"] = float(np.mean(f[f >= 0] == 1)) if (f >= 0).any() else 0.0
        out[f"n_queries_{int(r)}m"] = int(sum(1 for x in p if len(x)))
    return out


def chance_recall(positives: list[np.ndarray], n_database: int, n: int) -> float:
    """Expected AR@n of a uniformly random ranking: mean over queries with a positive of
    ``1 - C(M - P, n) / C(M, n)`` (P positives among M rows)."""
    vals = []
    for p in positives:
        if len(p):
            miss = 1.0
            for j in range(n):
                miss *= max(n_database - len(p) - j, 0) / max(n_database - j, 1)
            vals.append(1.0 - miss)
    return float(np.mean(vals)) if vals else 0.0


def position_estimates(dist: np.ndarray, d_xy: np.ndarray, q_xy: np.ndarray, *, shortlist: int = SHORTLIST,
                       top_n: int = DEFAULT_TOP_N) -> dict[str, np.ndarray]:
    """Per query of a ``(Q, M)`` ranking: fused position error (m), rank-1 centre error (m), confidence,
    support size (:func:`model.estimate.fuse_position` on the ``shortlist`` best rows)."""
    n_short = min(int(shortlist), dist.shape[1])
    top = ranking_from_distances(dist, top=n_short)
    err, err1, conf, sup = (np.zeros(len(dist)) for _ in range(4))
    for i in range(len(dist)):
        rows = top[i]
        e = fuse_position(d_xy[rows], dist[i, rows], top_n=top_n)
        err[i] = np.linalg.norm(e.xy - q_xy[i])
        err1[i] = np.linalg.norm(d_xy[rows[0]] - q_xy[i])
        conf[i], sup[i] = e.confidence, e.n_support
    return {"error_m": err, "rank1_error_m": err1, "confidence": conf, "n_support": sup}


def answer_estimates(answers: list[Answer], d_xy: np.ndarray, q_xy: np.ndarray) -> dict[str, np.ndarray]:
    """Per pipeline answer: fused position error (m), rank-1 centre error (m), confidence (before the
    calibrated out-of-area cap), support size and density ratio (NaN: undefined); truth ``q_xy (Q, 2)``."""
    q = len(answers)
    err, err1, conf, sup, ratio = (np.full(q, np.nan) for _ in range(5))
    for i, (cand, e) in enumerate(answers):
        if e is None:
            continue
        err[i] = np.linalg.norm(e.xy - q_xy[i])
        err1[i] = np.linalg.norm(d_xy[cand.rows[cand.order()[0]]] - q_xy[i])
        conf[i], sup[i] = e.confidence, e.n_support
        ratio[i] = np.nan if cand.area_ratio is None else cand.area_ratio
    return {"error_m": err, "rank1_error_m": err1, "confidence": conf, "n_support": sup, "density_ratio": ratio}


def auroc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (Mann-Whitney, ties averaged)."""
    from scipy.stats import rankdata

    labels = np.asarray(labels, bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0:
        return None
    r = rankdata(scores)
    return float((r[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def density_ratios(cos_dist: np.ndarray, graph: Any, k: int = DEFAULT_DENSITY_K) -> np.ndarray:
    """``(Q,)`` :func:`model.estimate.density_ratio` of each query from its ``(Q, M)`` cosine distances
    and the database graph (its ``sims``); NaN where undefined."""
    top = ranking_from_distances(cos_dist, top=min(int(k), cos_dist.shape[1]))
    vals = [density_ratio(cos_dist[i, top[i]], top[i], graph.sims, k) for i in range(len(cos_dist))]
    return np.array([np.nan if v is None else v for v in vals], np.float64)


def capped_confidences(confidence: np.ndarray, ratios: np.ndarray, max_ratio: float | None) -> np.ndarray:
    """``(Q,)`` fusion confidences after the out-of-area test (:func:`model.estimate.area_capped`)."""
    return np.array([area_capped(float(c), None if np.isnan(r) else float(r), max_ratio)
                     for c, r in zip(confidence, ratios, strict=True)], np.float64)


def confidence_figures(confidence: np.ndarray, rank1_ok: np.ndarray) -> dict[str, Any]:
    """Mean confidence of rank-1-correct / wrong queries, the AUROC of confidence for "rank 1 correct"
    and the share below :data:`model.estimate.DEFAULT_LOW_CONFIDENCE` (``(Q,)`` inputs)."""
    c, ok = np.asarray(confidence, np.float64), np.asarray(rank1_ok, bool)
    return {
        "confidence_mean_rank1_correct": float(c[ok].mean()) if ok.any() else None,
        "confidence_mean_rank1_wrong": float(c[~ok].mean()) if (~ok).any() else None,
        "confidence_auroc_rank1_correct": auroc(c, ok),
        "fraction_low_confidence": float(np.mean(c < DEFAULT_LOW_CONFIDENCE)) if len(c) else None,
        "fraction_low_confidence_rank1_correct": float(np.mean(c[ok] < DEFAULT_LOW_CONFIDENCE)) if ok.any() else None,
    }


def calibrate_area_test(ratios: np.ndarray, rank1_ok: np.ndarray, keep: float = AREA_TEST_KEEP) -> float | None:
    """``max_density_ratio``: the ``keep`` quantile of the density ratios of the rank-1-correct queries
    (None when there are none)."""
    r = np.asarray(ratios, np.float64)[np.asarray(rank1_ok, bool)]
    r = r[np.isfinite(r)]
    return coverage_quantile(r, keep) if len(r) else None


def auroc_inside_vs_outside(inside: np.ndarray, outside: np.ndarray) -> float | None:
    """AUROC of a score (higher = more in area) for telling ``inside (A,)`` from ``outside (B,)``."""
    a, b = np.asarray(inside, np.float64), np.asarray(outside, np.float64)
    return auroc(np.concatenate([a, b]), np.r_[np.ones(len(a), bool), np.zeros(len(b), bool)])


def area_test_figures(inside: np.ndarray, outside: np.ndarray, prefix: str = "") -> dict[str, Any]:
    """Share below :data:`model.estimate.DEFAULT_LOW_CONFIDENCE` of in-area and out-of-area confidences
    and the AUROC of confidence for "in area"."""
    a, b = np.asarray(inside, np.float64), np.asarray(outside, np.float64)
    return {f"{prefix}fraction_low_confidence_outside": float(np.mean(b < DEFAULT_LOW_CONFIDENCE)) if len(b) else None,
            f"{prefix}fraction_low_confidence_inside": float(np.mean(a < DEFAULT_LOW_CONFIDENCE)) if len(a) else None,
            f"{prefix}auroc_inside_vs_outside": auroc_inside_vs_outside(a, b)}


# -------------------------------------------------------------------------------------- evaluate


def embed_points(embedder: Any, points: np.ndarray, batch: int = 32) -> np.ndarray:
    """``embedder.embed`` in batches (``(K, N, 3) -> (K, D)``)."""
    if len(points) == 0:
        return np.zeros((0, int(embedder.descriptor_dim)), np.float32)
    return np.concatenate([embedder.embed(points[i : i + batch]) for i in range(0, len(points), batch)])


def _dataset(data_root: str | Path, cache: dict[Any, Any]) -> Campus3D:
    key = ("ds", str(data_root))
    if key not in cache:
        cache[key] = Campus3D(data_root)
    return cache[key]


def _eval_set(data_root: str | Path, idx: int, cache: dict[Any, Any]) -> EvalSetData:
    ds = _dataset(data_root, cache)
    key = ("set", str(data_root), idx)
    if key not in cache:
        cache[key] = load_eval_set(ds, idx, set_names(data_root, len(ds.eval_sets))[idx])
    return cache[key]


def _database_descriptors(embedder: Any, data: EvalSetData, cache: dict[Any, Any]) -> np.ndarray:
    """``(M, C)`` normalised descriptors of a set's database (cached per embedder and set)."""
    key = ("db", getattr(embedder, "model_hash", id(embedder)), data.key)
    if key not in cache:
        cache[key] = _normalise(embed_points(embedder, data.database))
    return cache[key]


def _partial_views(embedder: Any, data: EvalSetData, rotate: bool, seed: int, cache: dict[Any, Any]
                   ) -> PartialViews | None:
    """The set's :class:`PartialViews` (the database's occupancy cached per grid and set), None for an embedder
    that cannot score them (:func:`model.visibility.scores_partial_views`)."""
    from model.visibility import scores_partial_views

    if not scores_partial_views(embedder):
        return None
    grid = embedder.grid
    key = ("occupancy", grid, data.key)
    if key not in cache:
        parts = [embedder.occupancy(data.database[i : i + 256]) for i in range(0, len(data.database), 256)]
        cache[key] = np.concatenate(parts) if parts else np.zeros((0, len(grid[2]), grid[0], grid[1]), bool)
    return PartialViews(embedder, _query_points(data, rotate, seed, cache), cache[key])


def _query_descriptors(embedder: Any, data: EvalSetData, rotate: bool, seed: int, cache: dict[Any, Any]) -> np.ndarray:
    """``(Q, C)`` normalised descriptors of a set's queries, rotated by the seeded yaws or aligned (cached)."""
    key = ("fq", getattr(embedder, "model_hash", id(embedder)), data.key, bool(rotate), int(seed))
    if key not in cache:
        cache[key] = _normalise(embed_points(embedder, _query_points(data, rotate, seed, cache)))
    return cache[key]


def _query_points(data: EvalSetData, rotate: bool, seed: int, cache: dict[Any, Any]) -> np.ndarray:
    """``(Q, N, 3)`` a set's query points, rotated by the seeded yaws (cached) or aligned."""
    if not rotate:
        return data.queries
    from model.train import rotate_batch

    qkey = ("qrot", data.key, seed)
    if qkey not in cache:
        cache[qkey] = rotate_batch(data.queries, seed)[0]
    return cache[qkey]


def _query_rotations(embedder: Any, data: EvalSetData, rotate: bool, seed: int, yaw_tta: int,
                     cache: dict[Any, Any], batch: int = 32) -> np.ndarray:
    """``(Q, R, C)`` descriptors of a set's queries (rotated by the seeded yaws or aligned) under the ``yaw_tta``
    test-time rotations (:func:`model.pipeline.embed_rotations`, ``batch`` queries at a time; cached)."""
    key = ("fq_rot", getattr(embedder, "model_hash", id(embedder)), data.key, bool(rotate), int(seed), int(yaw_tta))
    if key not in cache:
        pts = _query_points(data, rotate, seed, cache)
        dim = int(embedder.descriptor_dim)
        parts = [embed_rotations(embedder, pts[i : i + batch], yaw_tta) for i in range(0, len(pts), batch)]
        cache[key] = np.concatenate(parts) if parts else np.zeros((0, int(yaw_tta), dim), np.float32)
    return cache[key]


def _queries_against(embedder: Any, data: EvalSetData, rotate: bool, seed: int, yaw_tta: int, fd: np.ndarray,
                     cache: dict[Any, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """``(Q, C)`` normalised query descriptors as the pipeline sees them against the database ``fd (M, C)``, and
    their rotations ``(Q, R, C)`` (normalised; None without): :func:`_query_descriptors` for ``yaw_tta`` 1 (and
    an embedder that needs no rotations, :func:`model.pipeline.query_rotations`), else each query's best rotation
    against ``fd`` (:func:`model.pipeline.pick_rotation`) and all of them."""
    yaw_tta = query_rotations(embedder, yaw_tta)
    if yaw_tta <= 1:
        return _query_descriptors(embedder, data, rotate, seed, cache), None
    rot = _query_rotations(embedder, data, rotate, seed, yaw_tta, cache)
    turns = rot / np.maximum(np.linalg.norm(rot, axis=2, keepdims=True), 1e-12)
    fq = _normalise(pick_rotation(InMemoryDatabase(fd), rot)[0]) if len(rot) else _normalise(rot[:, 0])
    return fq, turns.astype(np.float32)


def _database_graph(embedder: Any, data: EvalSetData, fd: np.ndarray, k: int, cache: dict[Any, Any]) -> Any:
    """The ER database graph of a set's database (``k_max = max(64, k)``, cached)."""
    from model.rerank import build_database_graph

    key = ("graph", getattr(embedder, "model_hash", id(embedder)), data.key, int(k))
    if key not in cache:
        cache[key] = build_database_graph(fd, k_max=max(DEFAULT_K_MAX, int(k)), k_default=int(k))
    return cache[key]


def _estimate_figures(est: dict[str, np.ndarray], est_init: dict[str, np.ndarray], ratios: np.ndarray,
                      r1_ok: np.ndarray, rerank: str = RERANK_ER) -> dict[str, Any]:
    """The result's ``estimate`` block from the pipeline's (re-ranked by ``rerank``) and initial estimates
    (``(Q,)`` arrays, m), the ``(Q,)`` density ratios and the ``(Q,)`` bool rank-1-correct flags."""
    n = len(r1_ok)
    radius = calibrate_radius(est["error_m"], 0.9) if n else float("nan")
    return {
        "method": f"fuse_position on the single-query shortlist re-ranked by {rerank} (top_n {DEFAULT_TOP_N}, "
                  "support 100 m)",
        "median_error_m": float(np.median(est["error_m"])) if n else None,
        "median_rank1_error_m": float(np.median(est["rank1_error_m"])) if n else None,
        "median_error_initial_m": float(np.median(est_init["error_m"])) if n else None,
        "radius_m_90": radius,
        "coverage_at_radius": coverage_of(est["error_m"], radius) if n else None,
        "coverage_at_100m": coverage_of(est["error_m"], 100.0) if n else None,
        "max_density_ratio": None,
        **confidence_figures(est["confidence"], r1_ok),
        "density_ratio_median_rank1_correct": float(np.nanmedian(ratios[r1_ok])) if r1_ok.any() else None,
        "density_ratio_median_rank1_wrong": float(np.nanmedian(ratios[~r1_ok])) if (~r1_ok).any() else None,
    }


def _per_query_lists(est: dict[str, np.ndarray], ratios: np.ndarray, r1_ok: np.ndarray) -> dict[str, list[Any]]:
    """The result's ``per_query`` lists (full precision: the out-of-area calibration and figures use them)."""
    return {"error_m": est["error_m"].round(2).tolist(),
            "fusion_confidence": est["confidence"].tolist(),
            "confidence": est["confidence"].tolist(),
            "density_ratio": [None if np.isnan(r) else float(r) for r in ratios],
            "rank1_correct": r1_ok.tolist()}


def _write_eval_outputs(result: dict[str, Any], data: EvalSetData, out_dir: str | Path, tag: str, plots: bool) -> None:
    """Set ``result["tag"]`` (and ``["figures"]`` when ``plots``), write the plots and ``<tag>.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result["tag"] = tag
    if plots:
        methods = result["methods"]
        title = f"{result['embedder']} on {data.name}, {result['heading']}, k={result['k']}"
        result["figures"] = {
            "recall_curve": str(plot_recall_curves({LABELS[m]: v["curve"] for m, v in methods.items()},
                                                   out / f"{tag}_recall_curve.png", title)),
            "recall_map": str(plot_recall_map(data.q_xy, data.d_xy,
                                              {LABELS[m]: methods[m]["first_hit"] for m in ("initial", "er_single",
                                                                                           "er_joint")},
                                              out / f"{tag}_recall_map.png", title)),
        }
    (out / f"{tag}.json").write_text(json.dumps(result, indent=1) + "\n")


def evaluate(
    embedder: Any,
    data_root: str | Path,
    *,
    eval_set: str | int = "heldout",
    k: int = 30,
    rotate_queries: bool = True,
    seed: int = 0,
    out_dir: str | Path | None = None,
    baselines: bool = True,
    shortlist: int = SHORTLIST,
    cache: dict[Any, Any] | None = None,
    plots: bool = True,
    tag: str | None = None,
    yaw_tta: int = 1,
    rerank: str = RERANK_ER,
    joint_k: int | None = None,
) -> dict[str, Any]:
    """Evaluate ``embedder`` on one evaluation set; returns the results dict (see the module docstring).
    ``rerank``: the pipeline's re-ranker, whose answers give the position estimate and its confidences.
    ``k``: ER's k of single-query ER (and of every answer of the pipeline); ``joint_k``: of joint ER (None: ``k``).

    ``cache``: a dict reused across calls (loaded sets, database descriptors and graphs per embedder).
    Writes ``<tag>.json``, ``<tag>_recall_curve.png`` and ``<tag>_recall_map.png`` into ``out_dir``.
    """
    cache = {} if cache is None else cache
    joint_k = int(joint_k or k)
    yaw_tta = query_rotations(embedder, yaw_tta)
    ds = _dataset(data_root, cache)
    idx = resolve_eval_set(data_root, eval_set, len(ds.eval_sets))
    data = _eval_set(data_root, idx, cache)
    emb_key = getattr(embedder, "model_hash", id(embedder))
    t0 = time.time()
    fd = _database_descriptors(embedder, data, cache)
    t_db = time.time() - t0
    t0 = time.time()
    fq, turns = _queries_against(embedder, data, rotate_queries, seed, yaw_tta, fd, cache)
    t_q = time.time() - t0
    graph = _database_graph(embedder, data, fd, k, cache)
    views = _partial_views(embedder, data, rotate_queries, seed, cache) if turns is not None else None
    dists, secs, answers = method_distances(fq, fd, k, baselines=baselines, shortlist=shortlist, graph=graph,
                                            centers=data.d_xy, rerank=rerank, joint_k=joint_k, turns=turns,
                                            views=views)
    methods = {m: rank_metrics(d, data.q_xy, data.d_xy) for m, d in dists.items()}
    est = answer_estimates(answers, data.d_xy, data.q_xy)
    est_init = position_estimates(dists["initial"], data.d_xy, data.q_xy, shortlist=shortlist)
    first = rank_metrics(answers_distances(answers, len(fd)), data.q_xy, data.d_xy)["first_hit"]  # the pipeline's
    r1_ok = np.array([h == 1 for h in first], bool)
    # the pipeline's density_ratio, on the eval's own cosine matrix (the same rows; keeps its float bits)
    ratios = density_ratios(dists["initial"], graph) if len(fq) else np.zeros(0)
    result: dict[str, Any] = {
        "embedder": getattr(embedder, "name", "?"), "model_hash": str(emb_key), "eval_set": idx,
        "eval_set_name": data.name,
        "heading": "unknown (random seeded yaw)" if rotate_queries else "aligned (east/north frame)",
        "rotate_queries": bool(rotate_queries), "seed": int(seed), "yaw_tta": int(yaw_tta), "k": int(k),
        "joint_k": joint_k,
        "shortlist": int(shortlist), "rerank": rerank, "n_queries": len(fq), "n_database": len(fd), "baseline_params": BASELINES if baselines else {},
        "seconds": {"embed_database": round(t_db, 2), "embed_queries": round(t_q, 2), **secs},
        "methods": methods,
        "estimate": _estimate_figures(est, est_init, ratios, r1_ok, rerank),
        "per_query": _per_query_lists(est, ratios, r1_ok),
    }
    if out_dir is not None:
        tag = tag or f"set{idx}_{'rot' if rotate_queries else 'aligned'}_{getattr(embedder, 'name', 'model')}"
        _write_eval_outputs(result, data, out_dir, tag, plots)
    return result


def _per_query_ratios(result: dict[str, Any]) -> np.ndarray:
    return np.array([np.nan if r is None else r for r in result["per_query"]["density_ratio"]], np.float64)


def apply_area_test(result: dict[str, Any], max_ratio: float | None, out_dir: str | Path | None = None) -> None:
    """Cap an :func:`evaluate` result's confidences with the calibrated ``max_ratio`` (in place): the
    per-query ``confidence`` and the estimate's confidence figures; rewrites ``<tag>.json`` in ``out_dir``."""
    pq = result["per_query"]
    conf = capped_confidences(np.asarray(pq["fusion_confidence"], np.float64), _per_query_ratios(result), max_ratio)
    pq["confidence"] = conf.tolist()
    result["estimate"]["max_density_ratio"] = max_ratio
    result["estimate"].update(confidence_figures(conf, np.asarray(pq["rank1_correct"], bool)))
    if out_dir is not None and result.get("tag"):
        (Path(out_dir) / f"{result['tag']}.json").write_text(json.dumps(result, indent=1) + "\n")


def _confidence_inputs(fq: np.ndarray, fd: np.ndarray, d_xy: np.ndarray, q_xy: np.ndarray, graph: Any,
                       k: int, rerank: str = RERANK_ER, turns: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per query of ``fq (Q, C)`` (rotations ``turns``, when embedded under several) against ``fd (M, C)``
    (centres ``d_xy (M, 2)``, truth ``q_xy (Q, 2)``, m): the pipeline's fusion confidence (single-query
    shortlist re-ranked by ``rerank``), density ratio and whether the rank-1 centre lies within the true-match
    radius."""
    est = answer_estimates(single_query_answers(fq, fd, k, graph=graph, centers=d_xy, rerank=rerank, turns=turns),
                           d_xy, q_xy)
    return {"confidence": est["confidence"], "density_ratio": density_ratios(cosine_distances(fq, fd, turns), graph),
            "rank1_ok": est["rank1_error_m"] < POSITIVE_RADIUS_M}


def out_of_area_split(embedder: Any, data_root: str | Path, eval_set: int, *, k: int, seed: int = 0,
                      margin_m: float = OUTSIDE_MARGIN_M, cache: dict[Any, Any] | None = None,
                      yaw_tta: int = 1, rerank: str = RERANK_ER) -> dict[str, Any]:
    """Out-of-area test inside one (held-out) city: four folds, each indexing the west, east, south or
    north half of its database (split at the median centre). Scans (rotated, ``seed``) with a true match
    among the indexed tiles are *in area*; scans farther than ``margin_m`` from every indexed centre lie
    *outside*. Returns the pooled per-query fusion confidences and density ratios of both groups
    (``inside``: also ``rank1_ok``) and the per-fold counts. With ``yaw_tta`` > 1 each fold's queries keep
    their best rotation against that fold's indexed half (what the service indexing only it would keep)."""
    from model.rerank import build_database_graph

    cache = {} if cache is None else cache
    data = _eval_set(data_root, eval_set, cache)
    fd = _database_descriptors(embedder, data, cache)
    inside: list[dict[str, np.ndarray]] = []
    outside: list[dict[str, np.ndarray]] = []
    folds = []
    for axis, side, label in ((0, 1, "west"), (0, -1, "east"), (1, 1, "south"), (1, -1, "north")):
        keep = (data.d_xy[:, axis] - np.median(data.d_xy[:, axis])) * side <= 0
        if keep.sum() < 2:
            continue
        nearest = np.min(np.linalg.norm(data.q_xy[:, None] - data.d_xy[keep][None], axis=-1), axis=1)
        q_in, q_out = nearest < POSITIVE_RADIUS_M, nearest > margin_m
        if not q_in.any() or not q_out.any():
            continue
        graph = build_database_graph(fd[keep], k_max=max(DEFAULT_K_MAX, int(k)), k_default=int(k))
        fq, turns = _queries_against(embedder, data, True, seed, yaw_tta, fd[keep], cache)
        for sel, acc in ((q_in, inside), (q_out, outside)):
            acc.append(_confidence_inputs(fq[sel], fd[keep], data.d_xy[keep], data.q_xy[sel], graph, k, rerank,
                                          None if turns is None else turns[sel]))
        folds.append({"indexed": label, "n_database": int(keep.sum()), "n_inside": int(q_in.sum()),
                      "n_outside": int(q_out.sum())})

    def pool(parts: list[dict[str, np.ndarray]], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        return {key: np.concatenate([p[key] for p in parts]) if parts else np.zeros(0) for key in keys}

    return {"eval_set": data.name, "margin_m": margin_m, "folds": folds,
            "inside": pool(inside, ("confidence", "density_ratio", "rank1_ok")),
            "outside": pool(outside, ("confidence", "density_ratio"))}


def ood_confidence(embedder: Any, data_root: str | Path, query_set: int, database_set: int, *, k: int,
                   seed: int = 0, cache: dict[Any, Any] | None = None, yaw_tta: int = 1,
                   rerank: str = RERANK_ER) -> dict[str, Any]:
    """Queries of ``query_set`` (rotated) against the database of another city (``database_set``): every
    answer is wrong (the scan lies outside the indexed area); returns their fusion confidences and
    density ratios."""
    cache = {} if cache is None else cache
    qdata, ddata = _eval_set(data_root, query_set, cache), _eval_set(data_root, database_set, cache)
    fd = _database_descriptors(embedder, ddata, cache)
    fq, turns = _queries_against(embedder, qdata, True, seed, yaw_tta, fd, cache)
    graph = _database_graph(embedder, ddata, fd, k, cache)
    inp = _confidence_inputs(fq, fd, ddata.d_xy, np.zeros((len(fq), 2)), graph, k, rerank, turns)
    return {"query_set": qdata.name, "database_set": ddata.name, "n_queries": len(fq),
            "confidence": inp["confidence"], "density_ratio": inp["density_ratio"]}


def _ratio_scores(ratios: np.ndarray) -> np.ndarray:
    """Higher = more in area: minus the density ratio (undefined ratios count as in area)."""
    return -np.nan_to_num(np.asarray(ratios, np.float64), nan=0.0)


def out_of_area_figures(embedder: Any, data_root: str | Path, test_idx: int, head: dict[str, Any],
                        max_ratio: float | None, *, k: int, seed: int = 0, cache: dict[Any, Any] | None = None,
                        other_city: int | None = None, yaw_tta: int = 1,
                        margin_m: float = OUTSIDE_MARGIN_M) -> dict[str, Any]:
    """The out-of-area test's figures under the calibrated ``max_ratio``: on :func:`out_of_area_split` of
    the held-out set (``split``, outside = farther than ``margin_m`` m) and, with ``other_city``, held-out scans against that city's database
    (``other_city``: in-area = the held-out run ``head``); each with the fusion confidence alone for
    comparison (``*_fusion_only``). The answers are re-ranked as ``head``'s were (its ``rerank``)."""
    rerank = str(head.get("rerank", RERANK_ER))
    out: dict[str, Any] = {"statistic": "density_ratio (model.estimate): query's k-th cosine distance / median "
                                        "k-th neighbour distance of its k nearest database rows",
                           "k": DEFAULT_DENSITY_K, "max_density_ratio": max_ratio, "keep": AREA_TEST_KEEP,
                           "calibrated_on": f"{head['eval_set_name']}, {head['heading']}: rank-1 correct queries",
                           "n_rank1_correct": int(np.sum(head["per_query"]["rank1_correct"]))}
    sp = out_of_area_split(embedder, data_root, test_idx, k=k, seed=seed, margin_m=margin_m, cache=cache,
                           yaw_tta=yaw_tta, rerank=rerank)
    ins, outs = sp["inside"], sp["outside"]
    c_in = capped_confidences(ins["confidence"], ins["density_ratio"], max_ratio)
    c_out = capped_confidences(outs["confidence"], outs["density_ratio"], max_ratio)
    ok = ins["rank1_ok"].astype(bool)
    out["split"] = {
        "eval_set": sp["eval_set"], "margin_m": sp["margin_m"], "folds": sp["folds"], "n_inside": len(c_in),
        "n_outside": len(c_out), "n_inside_rank1_correct": int(ok.sum()),
        **area_test_figures(c_in, c_out),
        "fraction_low_confidence_inside_rank1_correct": float(np.mean(c_in[ok] < DEFAULT_LOW_CONFIDENCE)) if ok.any()
        else None,
        "auroc_rank1_correct_vs_outside": auroc_inside_vs_outside(c_in[ok], c_out),
        "ratio_auroc_inside_vs_outside": auroc_inside_vs_outside(_ratio_scores(ins["density_ratio"]),
                                                                 _ratio_scores(outs["density_ratio"])),
        **area_test_figures(ins["confidence"], outs["confidence"], prefix="fusion_only_"),
    }
    if other_city is not None:
        ood = ood_confidence(embedder, data_root, test_idx, other_city, k=k, seed=seed, cache=cache, yaw_tta=yaw_tta,
                             rerank=rerank)
        c_head = np.asarray(head["per_query"]["confidence"], np.float64)
        c_o = capped_confidences(ood["confidence"], ood["density_ratio"], max_ratio)
        out["other_city"] = {
            "query_set": ood["query_set"], "database_set": ood["database_set"], "n_outside": ood["n_queries"],
            "note": "the database is a training city's: the model has seen its aerial tiles",
            **area_test_figures(c_head, c_o),
            "ratio_auroc_inside_vs_outside": auroc_inside_vs_outside(_ratio_scores(_per_query_ratios(head)),
                                                                     _ratio_scores(ood["density_ratio"])),
            **area_test_figures(np.asarray(head["per_query"]["fusion_confidence"], np.float64), ood["confidence"],
                                prefix="fusion_only_"),
        }
    return out


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def area_test_text(area: dict[str, Any]) -> str:
    """The out-of-area test's figures in words (for table.txt)."""
    thr = area["max_density_ratio"]
    sp = area["split"]
    lines = [f"out-of-area test (density ratio, k {area['k']}): threshold "
             f"{'none (no rank-1-correct held-out query)' if thr is None else f'{thr:.3f}'} "
             f"({100 * area['keep']:.0f} % of the {area['n_rank1_correct']} rank-1-correct held-out queries at or below)",
             f"  {sp['eval_set']} with half its database indexed ({len(sp['folds'])} folds), scans > {sp['margin_m']:g} m "
             f"outside it: {_pct(sp['fraction_low_confidence_outside'])} of {sp['n_outside']} outside scans below "
             f"confidence {DEFAULT_LOW_CONFIDENCE} (fusion confidence alone: "
             f"{_pct(sp['fusion_only_fraction_low_confidence_outside'])}); in area {_pct(sp['fraction_low_confidence_inside'])}"
             f" of {sp['n_inside']} ({_pct(sp['fraction_low_confidence_inside_rank1_correct'])} of the "
             f"{sp['n_inside_rank1_correct']} rank-1-correct); AUROC in area vs outside {_num(sp['auroc_inside_vs_outside'])} "
             f"(rank-1-correct vs outside {_num(sp['auroc_rank1_correct_vs_outside'])}; ratio alone {_num(sp['ratio_auroc_inside_vs_outside'])})"]
    if "other_city" in area:
        o = area["other_city"]
        lines.append(f"  {o['query_set']} scans vs the {o['database_set']} database ({o['note']}): "
                     f"{_pct(o['fraction_low_confidence_outside'])} of {o['n_outside']} below {DEFAULT_LOW_CONFIDENCE} "
                     f"(fusion alone {_pct(o['fusion_only_fraction_low_confidence_outside'])}); AUROC vs the held-out "
                     f"in-area queries {_num(o['auroc_inside_vs_outside'])} (ratio alone {_num(o['ratio_auroc_inside_vs_outside'])})")
    return "\n".join(lines)


@dataclass(frozen=True)
class KChoice:
    """ER's k per re-ranking: ``single`` for single-query ER (``/localize``), ``joint`` for joint ER over a
    batch (``/localize/batch``); database submaps."""

    single: int
    joint: int


def select_k(embedder: Any, sets: list[tuple[str | Path, int]], ks: list[int], *, rotate_queries: bool = True,
             seed: int = 0, cache: dict[Any, Any] | None = None, yaw_tta: int = 1) -> tuple[KChoice, list[dict]]:
    """Choose ER's k on validation sets (never a held-out city), ``sets`` as ``(data-set root, set index)``:
    the k of ``ks`` with the highest mean over the sets of AR@1 + mAP of single-query ER (``/localize``), and
    apart from it the k of joint ER (``/localize/batch``) by the same criterion on joint ER; the smaller k
    on a tie. Returns ``(KChoice, table)``, a row per k: ``{"k", "score", "joint_score", "sets": [{"data",
    "eval_set", "initial", "er_single", "er_joint"}]}`` (AR@1, AR@5, mAP as fractions)."""
    cache = {} if cache is None else cache
    table = []
    for k in ks:
        row: dict[str, Any] = {"k": k, "sets": []}
        for root, idx in sets:
            r = evaluate(embedder, root, eval_set=idx, k=k, rotate_queries=rotate_queries, seed=seed,
                         baselines=False, cache=cache, plots=False, yaw_tta=yaw_tta)
            row["sets"].append({"data": str(root), "eval_set": r["eval_set_name"]} | {
                m: {x: round(r["methods"][m][x], 4) for x in ("AR@1", "AR@5", "mAP")}
                for m in ("initial", "er_single", "er_joint")})
        for key, m in (("score", "er_single"), ("joint_score", "er_joint")):
            row[key] = round(float(np.mean([t[m]["AR@1"] + t[m]["mAP"] for t in row["sets"]])), 4)
        table.append(row)
    best, best_joint = (max(table, key=lambda t, key=key: (t[key], -t["k"])) for key in ("score", "joint_score"))
    return KChoice(single=int(best["k"]), joint=int(best_joint["k"])), table


# -------------------------------------------------------------------------------------- figures


def plot_recall_curves(curves: dict[str, list[float]], path: str | Path, title: str) -> Path:
    """AR@N (N = 1..25) per method into a PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    for i, (name, c) in enumerate(curves.items()):
        n = np.arange(1, len(c) + 1)
        ax.plot(n, 100 * np.asarray(c), marker="o" if i < 3 else ".", ms=3, lw=2.2 if i < 3 else 1.2, label=name)
    ax.set_xlabel("N (number of top database candidates)")
    ax.set_ylabel("Average Recall@N (%)")
    ax.set_xlim(1, max(len(c) for c in curves.values()) if curves else 25)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rank_category(first_hit: np.ndarray) -> np.ndarray:
    """Rank of the first true match -> category index 0..6 (R@1, ≤5, ≤10, ≤15, ≤20, ≤25, >25); -1: none."""
    f = np.asarray(first_hit)
    cat = np.full(len(f), len(RANK_BINS), np.int64)
    for j, b in reversed(list(enumerate(RANK_BINS))):
        cat[(f >= 1) & (f <= b)] = j
    cat[f < 0] = -1
    return cat


def plot_recall_map(q_xy: np.ndarray, d_xy: np.ndarray, first_hits: dict[str, list[int]], path: str | Path,
                    title: str) -> Path:
    """Query positions coloured by the rank of their first true match, one panel per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    colours = ["#1a9850", "#91cf60", "#d9ef8b", "#fee08b", "#fc8d59", "#e34a33", "#7f0000"]
    labels = ["R@1", "R@5", "R@10", "R@15", "R@20", "R@25", "R>25"]
    o = d_xy.min(0) if len(d_xy) else np.zeros(2)
    n = len(first_hits)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 5.4), squeeze=False)
    for ax, (name, fh) in zip(axes[0], first_hits.items(), strict=True):
        cat = rank_category(np.asarray(fh))
        ax.scatter(d_xy[:, 0] - o[0], d_xy[:, 1] - o[1], s=2, c="#dddddd", marker="s", lw=0)
        for j in range(len(colours)):
            s = cat == j
            ax.scatter(q_xy[s, 0] - o[0], q_xy[s, 1] - o[1], s=9, c=colours[j], lw=0)
        r1 = float(np.mean(cat[cat >= 0] == 0)) if (cat >= 0).any() else 0.0
        ax.set_title(f"{name}\nR@1 {100 * r1:.1f}%", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("easting - min (m)")
        ax.set_ylabel("northing - min (m)")
    handles = [Line2D([], [], marker="o", ls="", color=c, label=lab) for c, lab in zip(colours, labels, strict=True)]
    handles.append(Line2D([], [], marker="s", ls="", color="#dddddd", label="aerial submap centres"))
    fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------- table


def format_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    """Rows ``(label, metrics)`` -> a fixed-width table in percent."""
    cols = ["AR@1", "AR@5", "AR@1%", "mAP", "AR@1_25m", "AR@1_50m"]
    w = max([len(r[0]) for r in rows] + [10])
    lines = [f"{'ranking':<{w}}  " + "  ".join(f"{c:>8}" for c in cols)]
    for label, m in rows:
        lines.append(f"{label:<{w}}  " + "  ".join(f"{100 * m[c]:8.1f}" for c in cols))
    return "\n".join(lines)


def result_rows(result: dict[str, Any], prefix: str = "") -> list[tuple[str, dict[str, Any]]]:
    """Table rows of one :func:`evaluate` result."""
    return [(f"{prefix}{LABELS[m]}", v) for m, v in result["methods"].items()]


def chance_line(result: dict[str, Any]) -> str:
    """One line with the random-ranking AR@1 / AR@5 of a result's set."""
    m = result["methods"]["initial"]
    return f"(random ranking: AR@1 {100 * m['chance_AR@1']:.1f}, AR@5 {100 * m['chance_AR@5']:.1f})"


def _compact(result: dict[str, Any]) -> dict[str, Any]:
    """A result without the per-query lists (for cards and summaries)."""
    out = {k: v for k, v in result.items() if k != "per_query"}
    out["methods"] = {m: {k: v for k, v in d.items() if k not in ("first_hit",)} for m, d in result["methods"].items()}
    return out


def run_full_eval(model: str, data_root: str | Path, out_dir: str | Path, config: EvalConfig, *,
                  threads: int | None = None, device: str | None = None) -> dict[str, Any]:
    """The ``agloc eval`` pipeline (module docstring) that ``config`` describes: prints the tables, writes
    ``results.json`` (with ``config``, :meth:`EvalConfig.recorded`, and ``run``: the threads and device the
    call ran with), ``table.txt``, the per-run JSON and figures into ``out_dir``, and with
    ``config.write_card`` the model card. Run controls, not part of the config: ``threads``, torch (and
    FAISS) CPU threads for the call (:func:`model.runtime.threads`: restored on return, even on an error;
    None: unchanged); ``device``, the embedding device (None: CUDA when available). A config that does not
    fit the data set (a set index beyond its sets, ``er_k="auto"`` without a within-city set) raises
    :class:`ConfigDataError` (a ``ValueError``) before anything is written."""
    if not isinstance(config, EvalConfig):
        raise TypeError(f"config must be an EvalConfig, got {type(config).__name__}")
    with thread_scope(threads) as counts:
        return _full_eval(model, data_root, Path(out_dir), config, counts.torch, device)


class ConfigDataError(ValueError):
    """An :class:`EvalConfig` field that does not fit the data set; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def resolve_sets(data_root: str | Path, config: EvalConfig) -> tuple[Campus3D, int, list[str], list[int]]:
    """``(data set, held-out set index, set names, within-city set indices other than it)`` of ``config`` on
    ``data_root``; :class:`ConfigDataError` when ``eval_set`` names no set or ``er_k="auto"`` has no
    within-city set to choose on."""
    ds = Campus3D(data_root)
    n = len(ds.eval_sets)
    try:
        test_idx = resolve_eval_set(data_root, config.eval_set, n)
    except ValueError as exc:
        raise ConfigDataError("eval_set", str(exc)) from None
    names = set_names(data_root, n)
    within = [i for i, nm in enumerate(names) if "within-city" in nm and i != test_idx]
    if config.er_k == "auto" and not within and not config.er_k_on:
        raise ConfigDataError("er_k", "'auto' needs a within-city evaluation set besides the held-out one "
                              "(give k, or the sets that choose it)")
    return ds, test_idx, names, within


def _full_eval(model: str, data_root: str | Path, out: Path, config: EvalConfig, n_threads: int,
               device: str | None) -> dict[str, Any]:
    """:func:`run_full_eval` inside its thread setting (``n_threads`` torch threads in effect)."""
    from model.embed import Embedder, load_any

    c = config
    ds, test_idx, names, within = resolve_sets(data_root, c)
    k_on = k_sets(data_root, c, within) if c.er_k == "auto" else []
    cache: dict[Any, Any] = {("ds", str(data_root)): ds}
    emb = load_any(model, device=device)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"model": str(model), "embedder": emb.name, "model_hash": emb.model_hash,
                               "data_root": str(data_root), "test_set": names[test_idx], "seed": c.seed,
                               "yaw_tta": c.yaw_tta}
    t_all = time.time()
    if c.er_k == "auto":
        summary["k_selection"] = _select_k(emb, k_on, list(c.er_k_grid), c.rotate, c.seed, cache, c.yaw_tta)
        chosen = KChoice(summary["k_selection"]["k"], summary["k_selection"]["joint_k"])
    else:
        chosen = KChoice(int(c.er_k), int(c.er_k))
    ks = replace(chosen, joint=c.er_k_joint) if c.er_k_joint else chosen
    summary["k"], summary["joint_k"] = ks.single, ks.joint
    summary["rerank"] = rerank = pipeline_rerank(c, emb)
    variants = [c.rotate] if not c.both else [True, False]
    runs, tables = _heldout_runs(emb, data_root, names[test_idx], test_idx, ks, variants, seed=c.seed, out=out,
                                 baselines=c.baselines, handcrafted=c.handcrafted, cache=cache, yaw_tta=c.yaw_tta,
                                 rerank=rerank)
    if c.also_within:
        for i in within:
            r = evaluate(emb, data_root, eval_set=i, k=ks.single, rotate_queries=c.rotate, seed=c.seed, out_dir=out,
                         baselines=c.baselines, cache=cache,
                         tag=f"within{i}_{'unknown_heading' if c.rotate else 'aligned'}", yaw_tta=c.yaw_tta,
                         rerank=rerank, joint_k=ks.joint)
            runs[f"within{i}"] = r
            tables.append(_run_table(names[i], r, result_rows(r)))
    head = runs[f"heldout_{'unknown_heading' if variants[0] else 'aligned'}"]
    summary["out_of_area"], summary["calibration"] = _calibrate(
        emb, data_root, test_idx, runs, head, k=ks.single, seed=c.seed, cache=cache, out=out,
        other_city=within[0] if c.also_within and within else None, yaw_tta=c.yaw_tta,
        margin_m=c.outside_margin_m)
    summary["runs"] = {name: _compact(r) for name, r in runs.items()}
    summary["config"] = c.recorded()
    summary["run"] = {"threads": n_threads, "device": str(getattr(emb, "device", "cpu"))}
    summary["seconds"] = round(time.time() - t_all, 1)
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    text = _report_text(tables, head["estimate"], summary["calibration"], summary["out_of_area"])
    (out / "table.txt").write_text(text + "\n")
    print(text)
    if c.write_card and isinstance(emb, Embedder):
        _write_card_metrics(model, runs, summary)
    return summary


def pipeline_rerank(config: EvalConfig, embedder: Any) -> str:
    """The pipeline's re-ranker of an eval: ``config.rerank``, else the model card's ``calibration.rerank``, else
    ER (what ``/localize`` runs for a request that names none)."""
    from model.estimate import Calibration

    if config.rerank is not None:
        return str(config.rerank)
    card = Calibration.resolve(None, embedder).rerank
    return str(card) if card in RERANKERS else RERANK_ER


def k_sets(data_root: str | Path, config: EvalConfig, within: list[int]) -> list[tuple[str | Path, int]]:
    """The ``(data-set root, set index)`` pairs that choose ER's k for ``config.er_k='auto'``: ``config.er_k_on``
    (each ``DATA[:SET]``), else the first within-city set of ``data_root``; :class:`ConfigDataError` naming
    ``er_k_on`` for a root that is no data set or a set it lacks."""
    if not config.er_k_on:
        return [(data_root, within[0])]
    pairs: list[tuple[str | Path, int]] = []
    for spec in config.er_k_on:
        root, _, which = spec.rpartition(":")
        if not root or not (which.isdigit() or which in ("heldout", "within", *EVAL_SET_ALIASES)):
            root, which = spec, "heldout"
        try:
            n_sets = len(Campus3D(root).eval_sets)
            pairs.append((root, resolve_eval_set(root, EVAL_SET_ALIASES.get(which, which), n_sets)))
        except (ValueError, OSError) as exc:
            raise ConfigDataError("er_k_on", f"{spec}: {exc}") from None
    return pairs


def _select_k(emb: Any, sets: list[tuple[str | Path, int]], k_grid: list[int], rotate: bool, seed: int,
              cache: dict[Any, Any], yaw_tta: int = 1) -> dict[str, Any]:
    """``--er-k auto``: the ER ``k`` chosen on ``sets`` (:func:`select_k`); prints the grid and returns the
    summary's ``k_selection`` (``set``: the sets' names joined by "; ", criterion, ``k``, joint_criterion,
    ``joint_k``, table)."""
    chosen, k_table = select_k(emb, sets, k_grid, rotate_queries=rotate, seed=seed, cache=cache, yaw_tta=yaw_tta)
    names = "; ".join(t["eval_set"] for t in k_table[0]["sets"])
    print(f"k chosen on {names}: {chosen.single} (single-query ER), {chosen.joint} (joint ER)")
    for row in k_table:
        print(f"  k={row['k']:>3}: score {100 * row['score']:.1f} joint {100 * row['joint_score']:.1f}  " + "  ".join(
            f"[{t['eval_set']}] " + " ".join(f"{m} AR@1 {100 * t[m]['AR@1']:.1f} mAP {100 * t[m]['mAP']:.1f}"
                                            for m in ("initial", "er_single", "er_joint")) for t in row["sets"]))
    return {"set": names, "criterion": "max mean over the sets of AR@1 + mAP of single-query ER", "k": chosen.single,
            "joint_criterion": "max mean over the sets of AR@1 + mAP of joint ER", "joint_k": chosen.joint,
            "table": k_table}


def _heldout_runs(emb: Any, data_root: str | Path, set_name: str, test_idx: int, ks: KChoice, variants: list[bool],
                  *, seed: int, out: Path, baselines: bool, handcrafted: bool,
                  cache: dict[Any, Any], yaw_tta: int = 1, rerank: str = RERANK_ER) -> tuple[dict[str, Any], list[str]]:
    """:func:`evaluate` on the held-out set per heading variant (``True`` = unknown heading), beside the
    hand-crafted embedder when ``handcrafted`` (both answered by the pipeline under ``rerank``), ER's k per
    re-ranking ``ks``; returns ``(runs by tag, printed tables)``."""
    from model.handcrafted import HandcraftedEmbedder

    runs: dict[str, Any] = {}
    tables = []
    for rot in variants:
        vname = "unknown_heading" if rot else "aligned"
        r = evaluate(emb, data_root, eval_set=test_idx, k=ks.single, rotate_queries=rot, seed=seed, out_dir=out,
                     baselines=baselines, cache=cache, tag=f"heldout_{vname}", yaw_tta=yaw_tta, rerank=rerank,
                     joint_k=ks.joint)
        runs[f"heldout_{vname}"] = r
        rows = result_rows(r)
        if handcrafted and not isinstance(emb, HandcraftedEmbedder):
            hc = HandcraftedEmbedder()
            rh = evaluate(hc, data_root, eval_set=test_idx, k=ks.single, rotate_queries=rot, seed=seed, out_dir=out,
                          baselines=False, cache=cache, tag=f"heldout_{vname}_handcrafted", yaw_tta=yaw_tta,
                          rerank=rerank, joint_k=ks.joint)
            runs[f"heldout_{vname}_handcrafted"] = rh
            rows += result_rows(rh, prefix="hand-crafted: ")
        tables.append(_run_table(set_name, r, rows))
    return runs, tables


def _run_table(set_name: str, r: dict[str, Any], rows: list[tuple[str, dict[str, Any]]]) -> str:
    """One evaluated set's printed block: a title line, the methods table, the chance line."""
    tta = f", yaw TTA {r['yaw_tta']}" if int(r.get("yaw_tta", 1)) > 1 else ""
    joint = f", joint k={r['joint_k']}" if r["joint_k"] != r["k"] else ""
    return (f"== {set_name}, {r['heading']}{tta}, k={r['k']}{joint}, {r['n_queries']} queries x "
            f"{r['n_database']} db ==\n" + format_table(rows) + "\n" + chance_line(r))


def _calibrate(emb: Any, data_root: str | Path, test_idx: int, runs: dict[str, Any], head: dict[str, Any], *,
               k: int, seed: int, cache: dict[Any, Any], out: Path,
               other_city: int | None, yaw_tta: int = 1,
               margin_m: float = OUTSIDE_MARGIN_M) -> tuple[dict[str, Any], dict[str, Any]]:
    """Area test calibrated on ``head`` (the first held-out run) and applied to the embedder's runs (their
    ``<tag>.json`` rewritten), the out-of-area figures (split margin ``margin_m``, m) and the radius
    calibration (with a within-city cross-check when a within run exists) with ``joint_er_k``, ``head``'s k of
    joint ER, which the batch endpoint uses; returns ``(out_of_area, calibration)``."""
    est = head["estimate"]
    max_ratio = calibrate_area_test(_per_query_ratios(head), np.asarray(head["per_query"]["rank1_correct"], bool))
    for name, r in runs.items():
        if not name.endswith("handcrafted"):  # the threshold belongs to the evaluated embedder
            apply_area_test(r, max_ratio, out)
    area = out_of_area_figures(emb, data_root, test_idx, head, max_ratio, k=k, seed=seed, cache=cache,
                               other_city=other_city, yaw_tta=yaw_tta, margin_m=margin_m)
    calibration: dict[str, Any] = {
        "radius_m_90": round(float(est["radius_m_90"]), 2), "coverage": est["coverage_at_radius"],
        "n_queries": head["n_queries"], "eval_set": head["eval_set_name"], "heading": head["heading"],
        "estimator": est["method"], "rerank": str(head.get("rerank", RERANK_ER)), "joint_er_k": int(head["joint_k"]), "separation_ref": DEFAULT_SEPARATION_REF, "low_confidence": DEFAULT_LOW_CONFIDENCE,
        "max_density_ratio": max_ratio, "density_k": DEFAULT_DENSITY_K, "area_test_keep": AREA_TEST_KEEP,
        "median_error_m": est["median_error_m"],
        "confidence_auroc_rank1_correct": est["confidence_auroc_rank1_correct"],
        "fraction_low_confidence": est["fraction_low_confidence"],
        "fraction_low_confidence_rank1_correct": est["fraction_low_confidence_rank1_correct"],
        "out_of_area_fraction_low_confidence": area["split"]["fraction_low_confidence_outside"],
        "out_of_area": area,
    }
    w_runs = [r for name, r in runs.items() if name.startswith("within")]
    if w_runs:  # cross-check: a radius calibrated on the within-city set, its coverage on the held-out city
        r_w = calibrate_radius(np.asarray(w_runs[0]["per_query"]["error_m"]), 0.9)
        calibration["cross_check"] = {
            "radius_m_90_within_city": round(r_w, 2), "calibrated_on": w_runs[0]["eval_set_name"],
            "coverage_on_heldout": coverage_of(np.asarray(head["per_query"]["error_m"]), r_w)}
    return area, calibration


def _report_text(tables: list[str], est: dict[str, Any], c: dict[str, Any], area: dict[str, Any]) -> str:
    """``table.txt``: the tables, the position-estimate line of ``est`` (the held-out run's estimate),
    the calibration ``c`` (with its cross-check) and the area-test figures."""
    text = "\n\n".join(tables)
    text += (f"\n\nposition estimate ({est['method']}): median error {est['median_error_m']:.1f} m "
             f"(rank-1 centre {est['median_rank1_error_m']:.1f} m); 90 % radius {c['radius_m_90']:.1f} m, coverage "
             f"{100 * c['coverage']:.1f} % of {c['n_queries']} queries; confidence AUROC (rank-1 correct) "
             f"{_num(est['confidence_auroc_rank1_correct'])}, {_pct(est['fraction_low_confidence'])} of the queries "
             f"below {DEFAULT_LOW_CONFIDENCE} ({_pct(est['fraction_low_confidence_rank1_correct'])} of the rank-1-correct)")
    if "cross_check" in c:
        x = c["cross_check"]
        text += (f"\ncross-check: 90 % radius calibrated on {x['calibrated_on']}: {x['radius_m_90_within_city']:.1f} m, "
                 f"coverage on the held-out city {100 * x['coverage_on_heldout']:.1f} %")
    return text + "\n" + area_test_text(area)


CARD_POSE_KEYS: tuple[str, ...] = ("pose", "pose_note")
"""Keys of a card's ``calibration`` that ``agloc eval-pose --write-calibration`` writes; ``--write-card`` keeps them."""


def _write_card_metrics(model: str, runs: dict[str, Any], summary: dict[str, Any]) -> None:
    """Write the runs' metrics, the calibration (keeping the card's :data:`CARD_POSE_KEYS`) and (``--er-k auto``)
    the chosen ER ``k`` into the model card beside the weights ``model`` resolves to."""
    from model.embed import resolve_weights

    card_path = resolve_weights(model).with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["metrics"] = {name: {m: {x: round(v[x], 4) for x in ("AR@1", "AR@5", "AR@1%", "mAP", "AR@1_25m",
                                                               "AR@1_50m")}
                              for m, v in r["methods"].items()} | {"eval_set": r["eval_set_name"],
                                                                    "heading": r["heading"], "k": r["k"]}
                       for name, r in runs.items()}
    kept = {key: v for key, v in (card.get("calibration") or {}).items() if key in CARD_POSE_KEYS}
    card["calibration"] = summary["calibration"] | kept  # the registration's thresholds are agloc eval-pose's
    if "k_selection" in summary:
        sel = summary["k_selection"]
        card["er_k"] = {"k": summary["k"], "chosen_on": sel["set"], "criterion": sel["criterion"],
                        "scores": {str(t["k"]): t["score"] for t in sel["table"]},
                        "joint_k": sel["joint_k"], "joint_criterion": sel["joint_criterion"],
                        "joint_scores": {str(t["k"]): t["joint_score"] for t in sel["table"]}}
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    print(f"wrote metrics and calibration into {card_path}")
