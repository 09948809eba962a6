"""Position fusion, its calibration and its note on hand-made cases."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model.estimate import (
    DEFAULT_LOW_CONFIDENCE,
    Calibration,
    PoseCalibration,
    area_capped,
    calibrate_pose,
    calibrate_radius,
    coverage_of,
    coverage_quantile,
    density_ratio,
    fuse_and_explain,
    fuse_position,
)


def test_consistent_candidates_refine_rank1() -> None:
    centres = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [500.0, 500.0], [-20.0, 0.0], [900.0, 0.0]])
    dist = np.array([0.1, 0.2, 0.25, 0.3, 0.35, 0.9])
    e = fuse_position(centres, dist, top_n=5)
    w = np.array([1, 1 / 2, 1 / 3, 1 / 5])
    pts = centres[[0, 1, 2, 4]]
    assert np.allclose(e.xy, (pts * w[:, None]).sum(0) / w.sum())
    assert e.n_support == 4
    assert e.consistency == pytest.approx(w.sum() / (1 + 1 / 2 + 1 / 3 + 1 / 4 + 1 / 5))
    d_ref = np.median(dist)
    assert e.separation == pytest.approx((d_ref - 0.1) / d_ref)
    assert e.confidence == pytest.approx(e.consistency * min(1.0, e.separation / 0.5))


def test_unsorted_input_and_scattered_candidates_give_low_confidence() -> None:
    centres = np.array([[1000.0, 0.0], [0.0, 0.0], [0.0, 1000.0], [-1000.0, 0.0], [0.0, -1000.0]])
    dist = np.array([0.42, 0.4, 0.41, 0.43, 0.44])  # rank 1 is row 1
    e = fuse_position(centres, dist)
    assert np.array_equal(e.xy, [0.0, 0.0]) and e.n_support == 1
    assert e.confidence < 0.1


def test_single_candidate_and_errors() -> None:
    e = fuse_position(np.array([[5.0, 6.0]]), np.array([0.2]))
    assert np.array_equal(e.xy, [5.0, 6.0]) and e.n_support == 1 and e.separation == 0.0
    with pytest.raises(ValueError):
        fuse_position(np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValueError):
        fuse_position(np.zeros((2, 2)), np.zeros(3))


def test_calibrate_radius() -> None:
    errors = np.arange(1.0, 11.0)  # 1..10 m
    r = calibrate_radius(errors, 0.9)
    assert r == 9.0 and coverage_of(errors, r) == pytest.approx(0.9)
    assert calibrate_radius(errors, 1.0) == 10.0
    assert calibrate_radius(np.array([3.0]), 0.9) == 3.0
    with pytest.raises(ValueError):
        calibrate_radius(np.zeros(0))


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def test_density_ratio_flags_out_of_area_query() -> None:
    from model.rerank import build_database_graph

    rng = np.random.default_rng(0)
    centre = np.eye(8)[0]
    db = _unit(centre + 0.1 * rng.normal(size=(200, 8)))  # the indexed area: one dense blob of tiles
    graph = build_database_graph(db, k_max=32, k_default=5)
    inside = _unit(db[3] + 0.02 * rng.normal(size=8))  # a scan of an indexed place
    outside = _unit(centre + np.eye(8)[1] + 0.1 * rng.normal(size=8))  # a place the database does not hold

    def ratio(q: np.ndarray, k: int = 20) -> float:
        d = 1.0 - db @ q
        order = np.argsort(d)
        r = density_ratio(d[order], order, graph.sims, k)
        assert r is not None
        return r

    r_in, r_out = ratio(inside), ratio(outside)
    assert r_in < 2.0 < 5.0 < r_out
    # by hand: k-th query distance over the median k-th neighbour distance of the query's k nearest rows
    d = 1.0 - db @ outside
    order = np.argsort(d)
    assert r_out == pytest.approx(d[order[19]] / np.median(1.0 - graph.sims[order[:20], 19]), rel=1e-5)
    assert ratio(outside, k=500) == pytest.approx(d[order[31]] / np.median(1.0 - graph.sims[order[:32], 31]), rel=1e-5)
    centres = rng.uniform(0, 50, size=(10, 2))
    e_in = fuse_position(centres, d[:10], density_ratio=r_in, max_density_ratio=3.0)
    e_out = fuse_position(centres, d[:10], density_ratio=r_out, max_density_ratio=3.0)
    assert not e_in.out_of_area and e_out.out_of_area and e_out.density_ratio == r_out
    assert e_out.confidence <= DEFAULT_LOW_CONFIDENCE / 2 < e_in.confidence


def test_area_cap_is_the_fusion_confidence_capped() -> None:
    centres = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [40.0, 0.0]])
    dist = np.array([0.05, 0.3, 0.35, 0.4])
    plain = fuse_position(centres, dist)
    assert plain.confidence > 0.3 and plain.density_ratio is None and not plain.out_of_area
    for ratio, limit in ((1.5, 2.0), (2.5, 2.0), (2.5, None), (None, 2.0)):
        e = fuse_position(centres, dist, density_ratio=ratio, max_density_ratio=limit, low_confidence=0.4)
        assert e.confidence == area_capped(plain.confidence, ratio, limit, 0.4)
        assert e.out_of_area == (ratio == 2.5 and limit == 2.0)
    assert area_capped(0.9, 2.5, 2.0, 0.4) == 0.2 and area_capped(0.1, 2.5, 2.0, 0.4) == 0.1
    assert density_ratio(np.zeros(0), np.zeros(0, np.int64), np.zeros((3, 2), np.float32)) is None
    assert density_ratio(np.array([0.1]), np.array([0]), np.ones((3, 2), np.float32)) is None  # duplicate tiles
    assert coverage_quantile(np.array([3.0, 1.0, 2.0, 4.0]), 0.75) == 3.0


def test_fuse_and_explain() -> None:
    # shortlist in final order: four consistent tiles, an outlier at rank 4, two poor candidates
    c = np.array([[0.0, 0.0], [19.0, 0.0], [0.0, 19.0], [500.0, 500.0], [19.0, 19.0], [900.0, 0.0], [0.0, 900.0]])
    dist = np.array([0.05, 0.08, 0.09, 0.1, 0.3, 0.5, 0.6])
    e = fuse_and_explain(c, dist, None, calibration=Calibration(radius_m_90=42.0))
    w = 1 / np.array([1, 2, 3, 5])
    expect = (c[[0, 1, 2, 4]] * w[:, None]).sum(0) / w.sum()
    assert e.xy == pytest.approx(expect) and e.radius_m == 42.0
    assert e.confidence > 0.5 and "4/5 top matches agree" in e.note
    scattered = np.array([[0.0, 0.0], [400.0, 0.0], [0.0, 400.0], [800.0, 0.0], [0.0, 800.0]])
    e2 = fuse_and_explain(scattered, np.full(5, 0.5), None)
    assert e2.xy == pytest.approx([0.0, 0.0]) and e2.confidence < 0.3 and e2.note.startswith("low confidence")
    capped = Calibration(max_density_ratio=4.0)
    e3 = fuse_and_explain(c, dist, 6.0, calibration=capped)
    assert e3.confidence <= capped.low_confidence / 2 and "outside the indexed area" in e3.note and "6.0x" in e3.note
    assert fuse_and_explain(c, dist, 3.0, calibration=capped).confidence == e.confidence


def test_calibration_sources() -> None:
    class S:
        manifest: dict = {"calibration": {"radius_m_90": 33.0, "low_confidence": 0.2}}

    class E:
        config: dict = {"calibration": {"radius_m_90": 77.0}}

    assert Calibration.resolve(S()).radius_m_90 == 33.0 and Calibration.resolve(S()).low_confidence == 0.2
    S.manifest = {"calibration": {"radius_m_90": 33.0, "max_density_ratio": 7.5, "density_k": 10}}
    assert (Calibration.resolve(S()).max_density_ratio, Calibration.resolve(S()).density_k) == (7.5, 10)
    assert Calibration.resolve(S()).separation_ref == 0.5 and Calibration().max_density_ratio is None
    S.manifest = {"extra": {"calibration": {"radius_m_90": 44.0}}}
    assert Calibration.resolve(S()).radius_m_90 == 44.0
    S.manifest = {}
    assert Calibration.resolve(S(), E()).radius_m_90 == 77.0 and Calibration.resolve(S(), E()).source == "model card"
    assert Calibration.resolve(S()).radius_m_90 == 100.0 and Calibration.resolve(S()).source == "default"
    assert Calibration.resolve(S()).rerank is None
    E.config = {"calibration": {"radius_m_90": 77.0, "rerank": "none"}}
    assert Calibration.resolve(S(), E()).rerank == "none"


def test_calibrate_pose_excludes_wrong_outside_and_ambiguous_answers() -> None:
    # in-area poses: 6 right (err 1 m), one wrong with a high score, one right but ambiguous (ratio 1.05)
    score = np.array([0.40, 0.35, 0.32, 0.30, 0.28, 0.26, 0.45, 0.50])
    ratio = np.array([1.6, 1.5, 1.4, 1.3, 1.25, 1.2, 1.15, 1.05])
    err = np.array([1.0, 0.5, 1.5, 2.0, 0.8, 1.2, 300.0, 0.3])
    head = np.array([1.0, 2.0, 0.5, 1.5, 1.0, 3.0, 90.0, 0.1])
    out_score, out_ratio = np.array([0.27, 0.20]), np.array([1.22, 1.0])  # an outside scan that fits well
    c = calibrate_pose(score, ratio, err, head, out_score, out_ratio)
    # verifies the five right, unambiguous poses scoring above the outside scan; not the wrong one, the
    # outside one (max_outside 0) or the ambiguous one, whatever their scores; the strictest such pair
    assert (c.min_score, c.min_ratio) == (0.28, 1.2)
    verified = (score >= c.min_score) & (ratio >= c.min_ratio)
    assert verified.tolist() == [True, True, True, True, True, False, False, False]
    assert c.radius_m_90 == pytest.approx(np.quantile(err[verified], 0.9))
    with pytest.raises(ValueError, match="no verification threshold"):
        calibrate_pose(score[6:7], ratio[6:7], err[6:7], head[6:7], out_score, out_ratio)
    # scans with too little structure are never verified, and do not constrain the thresholds
    cells = np.array([2000, 2000, 2000, 2000, 2000, 2000, 300, 2000])
    c2 = calibrate_pose(score, ratio, err, head, out_score, out_ratio, cells=cells,
                        outside_cells=np.array([400, 2000]), min_cells=1000)
    assert (c2.min_score, c2.min_ratio, c2.min_cells) == (0.26, 1.2, 1000)  # the wrong and the outside scan lack structure
    assert PoseCalibration.from_mapping(c2.to_mapping(), "card") == replace(c2, source="card")
