"""Registration of a ground scan to an nDSM raster (model.registration) on tiny synthetic towns."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage
from towns import ORIGIN, SIZE_M, town, town_reader, wall_scan

from model.estimate import Calibration, PoseCalibration
from model.pipeline import (
    GeoPrior,
    InMemoryDatabase,
    Pipeline,
    Query,
    QueryConfig,
    RegistrationStage,
    map_threads,
)
from model.registration import (
    DEFAULT_REGISTRATION,
    BandWindow,
    EdgeMap,
    MapWindow,
    Peak,
    Registrar,
    Registration,
    _block_max,
    _BuildCache,
    _dilate_cross,
    _erode_cross,
    _inverse_corner,
    _known,
    _neighbour_count,
    _occupied_cells,
    array_reader,
    correlate,
    map_band,
    register,
    register_candidates,
    register_prior,
    scan_structure,
)


def _yaw_err(a: float, b: float) -> float:
    return abs((math.degrees(a - b) + 180.0) % 360.0 - 180.0)


def test_map_band_marks_outlines_only():
    nd = np.zeros((20, 20), np.float32)
    nd[5:15, 5:15] = 10.0
    band, _ = map_band(nd, 0.5, DEFAULT_REGISTRATION.__class__(band_m=0.0, inward_band_m=0.0))
    assert band[5, 5:15].all() and band[5:15, 5].all() and band[14, 5:15].all()
    assert band[6:14, 6:14].sum() == 0 and band[:5].sum() == 0
    inward, _ = map_band(nd, 0.5, DEFAULT_REGISTRATION.__class__(band_m=0.0, inward_band_m=1.0))
    assert inward[5:7, 5:15].all() and inward[7, 7:13].sum() == 0 and inward[:5].sum() == 0  # 2 cells in


def test_map_band_roof_holes_shadows_and_the_unknown():
    nd = np.full((80, 80), np.nan, np.float32)
    nd[:, :40] = 0.0
    nd[10:20, 10:20] = 10.0
    nd[14, 14] = nd[14, 15] = np.nan  # holes in a roof (sparse ALS): roof
    nd[10:20, 20:24] = np.nan  # the shadow beside a wall: ground, so the wall stays an outline
    cfg = DEFAULT_REGISTRATION.__class__(band_m=0.0, inward_band_m=0.0, unknown_m=8.0)
    band, known = map_band(nd, 0.5, cfg)
    assert band[10, 10:20].all() and band[10:20, 19].all() and band[11:19, 11:19].sum() == 0
    assert band[:, 20:24].sum() == 0
    assert known[:, :56].all() and not known[:, 57:].any()  # 8 m = 16 cells beyond the data


def test_masked_correlation_is_zncc_over_known_cells_scaled_by_coverage():
    rng = np.random.default_rng(3)
    known = np.ones((60, 60), np.float32)
    known[:, :25] = 0.0
    band = (rng.random((60, 60)) < 0.2).astype(np.float32) * known
    t = (rng.random((2, 21, 21)) < 0.1).astype(np.float32)
    z = correlate(BandWindow(MapWindow(band, 0.0, 60.0, 1.0), known), t, np.zeros(2), min_coverage=0.5).zncc
    for y, p, q in [(0, 5, 20), (1, 30, 30), (1, 0, 39)]:
        m = known[p : p + 21, q : q + 21].ravel() > 0
        want = np.corrcoef(band[p : p + 21, q : q + 21].ravel()[m], t[y].ravel()[m])[0, 1] * math.sqrt(m.mean())
        assert z[y, p, q] == pytest.approx(want, abs=1e-5)
    assert (z[:, :, :4] == 0).all()  # less than half the box known: not a candidate placement
    full = correlate(BandWindow(MapWindow(band, 0.0, 60.0, 1.0), None), t, np.zeros(2)).zncc
    assert np.allclose(z[:, :, 25:], full[:, :, 25:], atol=1e-5)  # fully known boxes: plain ZNCC


def test_scan_structure_keeps_walls_drops_ground():
    _, boxes = town(1)
    xyz = wall_scan(boxes, (ORIGIN[0] + 200, ORIGIN[1] + 200), 0.3, seed=2)
    st = scan_structure(xyz)
    assert len(st) > 100
    assert np.hypot(st.xy[:, 0], st.xy[:, 1]).max() <= DEFAULT_REGISTRATION.scan_radius_m + 1
    only_ground = xyz[xyz[:, 2] < -1.5]
    assert len(scan_structure(only_ground)) == 0


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_register_recovers_pose(seed):
    ndsm, boxes = town(seed)
    rng = np.random.default_rng(seed)
    sensor = (ORIGIN[0] + rng.uniform(120, 280), ORIGIN[1] + rng.uniform(120, 280))
    yaw = float(rng.uniform(-math.pi, math.pi))
    xyz = wall_scan(boxes, sensor, yaw, seed)
    off = rng.uniform(-40, 40, 2)
    cx, cy = sensor[0] + off[0], sensor[1] + off[1]
    reg = register(scan_structure(xyz), (cx - 50, cy - 50, cx + 50, cy + 50), town_reader(ndsm))
    assert isinstance(reg, Registration)
    assert math.hypot(reg.easting - sensor[0], reg.northing - sensor[1]) < 0.5
    assert _yaw_err(reg.yaw_rad, yaw) < 1.0
    assert reg.score > 0.2 and reg.peak_ratio > 1.1  # the card's verification bound
    assert reg.heading_deg == pytest.approx((90 - math.degrees(reg.yaw_rad)) % 360)


def test_scan_from_another_town_scores_low():
    ndsm, _ = town(6)
    _, other = town(7)
    xyz = wall_scan(other, (ORIGIN[0] + 200, ORIGIN[1] + 200), 1.0, seed=8)
    reg = register(scan_structure(xyz), (ORIGIN[0] + 150, ORIGIN[1] + 150, ORIGIN[0] + 250, ORIGIN[1] + 250),
                   town_reader(ndsm))
    ndsm_true, boxes = town(7)
    true = register(scan_structure(xyz), (ORIGIN[0] + 150, ORIGIN[1] + 150, ORIGIN[0] + 250, ORIGIN[1] + 250),
                    town_reader(ndsm_true))
    assert reg is not None and true is not None
    assert true.score > reg.score + 0.1
    assert true.peak_ratio > reg.peak_ratio


def test_too_little_structure_gives_none():
    ndsm, _ = town(9)
    flat = np.column_stack([np.random.default_rng(0).uniform(-30, 30, (5000, 2)), np.full(5000, -2.0)])
    assert register(scan_structure(flat), (ORIGIN[0] + 100, ORIGIN[1] + 100, ORIGIN[0] + 200, ORIGIN[1] + 200),
                    town_reader(ndsm)) is None


def test_blocks_shared_between_regions_give_the_same_map():
    """The coarse map of a region does not depend on which other regions were searched before."""
    ndsm, boxes = town(10)
    sensor = (ORIGIN[0] + 210, ORIGIN[1] + 190)
    st = scan_structure(wall_scan(boxes, sensor, 0.7, seed=11))
    region = (sensor[0] - 50, sensor[1] - 50, sensor[0] + 50, sensor[1] + 50)
    a = Registrar(st, EdgeMap(town_reader(ndsm))).coarse_map(region)[0]
    warm = Registrar(st, EdgeMap(town_reader(ndsm)))
    warm.coarse_map((sensor[0] - 150, sensor[1] - 20, sensor[0] - 60, sensor[1] + 80))
    b = warm.coarse_map(region)[0]
    np.testing.assert_array_equal(a, b)


def test_band_from_chunks_is_the_whole_map_band():
    """A window assembled from cached fine chunks equals map_band of the whole raster (here with a no-data
    hole and 40 m of no data around it), cropped and max-pooled: no artefacts of the window's own edges,
    whatever was read before."""
    ndsm, _ = town(12)
    ndsm[300:380, 500:640] = np.nan  # a hole in the survey, wider than unknown_m
    pad = 80  # cells of 0.5 m of no data around the survey, past every window below
    full = np.pad(ndsm, pad, constant_values=np.nan)
    x_min, y_max = ORIGIN[0] - pad * 0.5, ORIGIN[1] + SIZE_M + pad * 0.5
    band, known = map_band(full, 0.5)
    edges = EdgeMap(town_reader(ndsm))
    assert edges.chunk_margin == 17  # unknown_m 8 m = 16 cells, the farthest reach, plus one
    rng = np.random.default_rng(4)
    for _ in range(12):
        x0 = ORIGIN[0] + rng.uniform(-30, SIZE_M - 60)
        y0 = ORIGIN[1] + rng.uniform(-30, SIZE_M - 60)
        size, res = rng.uniform(20, 90), float(rng.choice([0.5, 1.0]))
        win = edges.band((x0, y0, x0 + size, y0 + size), res)
        c0 = round((win.band.x_min - x_min) / 0.5)
        r0 = round((y_max - win.band.y_max) / 0.5)
        h, w = (v * round(res / 0.5) for v in win.band.shape)
        f = round(res / 0.5)
        np.testing.assert_array_equal(win.band.values, _block_max(band[r0:r0 + h, c0:c0 + w], f))
        k = _block_max(known[r0:r0 + h, c0:c0 + w], f)
        np.testing.assert_array_equal(np.ones_like(k) if win.known is None else win.known, k)
        assert win.band.x_min <= x0 and win.band.bounds[2] >= x0 + size and win.band.res == res
    hole = edges.band((ORIGIN[0] + 240, ORIGIN[1] + 200, ORIGIN[0] + 330, ORIGIN[1] + 260), 1.0)
    assert hole.known is not None and 0 < hole.known.mean() < 1


def test_build_cache_builds_each_key_once_and_evicts_the_least_recent():
    import time
    from concurrent.futures import ThreadPoolExecutor

    calls = []

    def build(i: int, j: int) -> tuple[int, int]:
        calls.append((i, j))
        time.sleep(0.02)  # long enough for the other threads to ask while it is being built
        return (i, j)

    cache = _BuildCache(build, max_items=2)
    with ThreadPoolExecutor(4) as pool:
        assert list(pool.map(lambda _: cache.get((0, 0)), range(8))) == [(0, 0)] * 8
    assert calls == [(0, 0)]
    for key in ((0, 1), (0, 0), (1, 1)):  # (0, 1) is now the least recently used: evicted by (1, 1)
        cache.get(key)
    cache.get((0, 0))
    assert calls == [(0, 0), (0, 1), (1, 1)]
    cache.get((0, 1))
    assert calls[-1] == (0, 1)


def test_array_reader_windows_and_pooling():
    nd = np.arange(16, dtype=np.float32).reshape(4, 4)
    read = array_reader(nd, 0.0, 4.0, 1.0)
    w = read((0.0, 0.0, 4.0, 4.0), 2.0)
    np.testing.assert_array_equal(w.values, [[5, 7], [13, 15]])
    assert (w.x_min, w.y_max, w.res) == (0.0, 4.0, 2.0)
    out = read((-2.0, 2.0, 2.0, 6.0), 1.0)
    assert np.isnan(out.values[:2]).all() and out.values[2, 2] == 0.0


def test_register_candidates_ranks_the_true_place_first():
    ndsm, boxes = town(12)
    sensor = (ORIGIN[0] + 190, ORIGIN[1] + 230)
    st = scan_structure(wall_scan(boxes, sensor, -2.0, seed=13))
    centers = np.array([[ORIGIN[0] + 80, ORIGIN[1] + 90], [sensor[0] + 30, sensor[1] - 20], [ORIGIN[0] + 320, ORIGIN[1] + 70]])
    peaks, best, whole = register_candidates(Registrar(st, EdgeMap(town_reader(ndsm))), centers, 50.0)
    assert not whole  # no extent given: only the candidates' blocks
    assert best is not None and math.hypot(best.easting - sensor[0], best.northing - sensor[1]) < 0.5
    scores = [p.zncc for p in peaks]
    assert int(np.argmax(scores)) == 1


def test_ambiguous_coarse_places_are_chosen_by_the_fine_fit():
    """Two coarse places nearly tied (ratio under ``rescore_below_ratio``): the one the fine search fits
    better wins, and its ratio says it was not the coarse best; a clear coarse best is kept unrefined."""
    ndsm, boxes = town(16)
    sensor = (ORIGIN[0] + 200, ORIGIN[1] + 210)
    reg = Registrar(scan_structure(wall_scan(boxes, sensor, 0.9, seed=17)), EdgeMap(town_reader(ndsm)))
    true = next(p for p in reg.coarse_peaks((sensor[0] - 5, sensor[1] - 5, sensor[0] + 5, sensor[1] + 5), 1))
    wrong = Peak(ORIGIN[0] + 90, ORIGIN[1] + 300, true.yaw + 1.0, true.zncc * 1.05)
    picked = reg.best([wrong, true])
    assert picked is not None and math.hypot(picked.easting - sensor[0], picked.northing - sensor[1]) < 0.5
    assert picked.score == true.zncc and picked.peak_ratio == pytest.approx(1 / 1.05)
    clear = Peak(wrong.easting, wrong.northing, wrong.yaw, true.zncc * 1.3)
    kept = reg.best([clear, true])
    assert kept is not None and math.hypot(kept.easting - sensor[0], kept.northing - sensor[1]) > 50
    assert kept.peak_ratio == pytest.approx(1.3)


def test_the_fine_fit_searches_deep_into_an_ambiguous_coarse_list():
    """Repeated blocks: the true place can sit far down the coarse list behind look-alikes scoring up to
    ``rescore_below_ratio`` times higher; every one of the first ``rescore_top`` is searched again."""
    ndsm, boxes = town(16)
    sensor = (ORIGIN[0] + 200, ORIGIN[1] + 210)
    reg = Registrar(scan_structure(wall_scan(boxes, sensor, 0.9, seed=17)), EdgeMap(town_reader(ndsm)))
    cfg = reg.cfg
    assert cfg.rescore_top >= 20 and cfg.rescore_below_ratio > 1.1
    true = next(p for p in reg.coarse_peaks((sensor[0] - 5, sensor[1] - 5, sensor[0] + 5, sensor[1] + 5), 1))
    lead = (1 + cfg.rescore_below_ratio) / 2  # above the old 1.1, under the threshold
    grid = [(ORIGIN[0] + 15 + 30 * (i % 13), ORIGIN[1] + 15 + 30 * (i // 13)) for i in range(169)]
    away = [xy for xy in grid if math.hypot(xy[0] - sensor[0], xy[1] - sensor[1]) > 60][: cfg.rescore_top]
    step = (lead - 1.0) / (2 * cfg.rescore_top)  # all of them still above the true place
    wrong = [Peak(x, y, true.yaw + 0.3 * i, true.zncc * (lead - step * i)) for i, (x, y) in enumerate(away)]
    assert len(wrong) == cfg.rescore_top
    picked = reg.best([*wrong[:-1], true])
    assert picked is not None and math.hypot(picked.easting - sensor[0], picked.northing - sensor[1]) < 0.5
    assert picked.peak_ratio == pytest.approx(1 / lead)
    # one place further down than rescore_top is not searched again
    missed = reg.best([*wrong, true])
    assert missed is not None and math.hypot(missed.easting - sensor[0], missed.northing - sensor[1]) > 50
    # the coarse best kept after the search: its ratio is the smaller of the coarse one and the 1 m one —
    # here the coarse one, as the look-alike fits far worse on the 1 m grid ...
    look_alike = Peak(wrong[0].easting, wrong[0].northing, wrong[0].yaw, true.zncc / 1.15)
    kept = reg.best([true, look_alike])
    assert kept is not None and math.hypot(kept.easting - sensor[0], kept.northing - sensor[1]) < 0.5
    assert reg.rescore(true) / reg.rescore(look_alike) > 1.15 and kept.peak_ratio == pytest.approx(1.15)
    # ... and the 1 m one when a second place fits as well there (the same place listed twice): ratio 1
    twin = reg.best([true, Peak(true.easting, true.northing, true.yaw, true.zncc / 1.15)])
    assert twin is not None and twin.peak_ratio == pytest.approx(1.0)


def test_register_prior_searches_a_circle():
    ndsm, boxes = town(14)
    sensor = (ORIGIN[0] + 150, ORIGIN[1] + 260)
    st = scan_structure(wall_scan(boxes, sensor, 2.5, seed=15))
    edges = EdgeMap(town_reader(ndsm))
    reg = register_prior(Registrar(st, edges), (sensor[0] + 60, sensor[1] - 40), 100.0)
    assert reg is not None and math.hypot(reg.easting - sensor[0], reg.northing - sensor[1]) < 0.5
    # the true place outside the circle: the answer stays inside it
    far = register_prior(Registrar(st, edges), (sensor[0] + 120, sensor[1]), 50.0)
    assert far is None or math.hypot(far.easting - sensor[0] - 120, far.northing - sensor[1]) <= 52.0


class _ConstantEmbedder:
    """Every scan gets the same descriptor: retrieval is useless, registration alone must find the place."""

    def embed(self, points: np.ndarray) -> np.ndarray:
        return np.tile(np.eye(1, 8, 3, dtype=np.float32), (len(points), 1))


def _town_db(ndsm: np.ndarray) -> InMemoryDatabase:
    g = np.arange(50.0, SIZE_M - 49.0, 19.0)
    centers = np.array([(ORIGIN[0] + x, ORIGIN[1] + y) for y in g for x in g])
    desc = np.random.default_rng(0).normal(size=(len(centers), 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return InMemoryDatabase(desc, centers, ndsm=town_reader(ndsm),
                            lonlat_to_xy=lambda lon, lat: (ORIGIN[0] + 1000 * lon, ORIGIN[1] + 1000 * lat))


def test_pipeline_registers_reranks_and_answers_a_pose():
    ndsm, boxes = town(20)
    sensor, yaw = (ORIGIN[0] + 233.0, ORIGIN[1] + 171.0), 0.9
    xyz = wall_scan(boxes, sensor, yaw, seed=21)
    # a box town's scans show a few hundred structure cells: below the card's floor
    pipe = Pipeline(_town_db(ndsm), _ConstantEmbedder(), calibration=Calibration(pose=PoseCalibration(min_cells=200)))
    assert isinstance(pipe.verify, RegistrationStage)
    res = pipe.run(Query(xyz=xyz), QueryConfig(rerank="none", top_k=5))
    pose = res.pose
    assert pose is not None and pose.verified and pose.mode == "candidates"
    assert pose.structure_cells == len(scan_structure(xyz)) >= 200
    strict = Pipeline(_town_db(ndsm), _ConstantEmbedder(),
                      calibration=Calibration(pose=PoseCalibration(min_cells=pose.structure_cells + 1)))
    same = strict.run(Query(xyz=xyz), QueryConfig(rerank="none", top_k=5)).pose
    assert same is not None and not same.verified and same.easting == pose.easting  # too little structure
    assert math.hypot(pose.easting - sensor[0], pose.northing - sensor[1]) < 0.5 and _yaw_err(pose.yaw_rad, yaw) < 1
    assert pose.radius_m == pipe.calibration.pose.radius_m_90
    first = pipe.db.centers[res.rows[0]]
    nearest = np.hypot(*(pipe.db.centers - [pose.easting, pose.northing]).T).min()
    assert math.hypot(*(first - [pose.easting, pose.northing])) == pytest.approx(nearest)
    assert "verify" in res.query.timing_ms
    partial = pipe.run(Query(xyz=xyz), QueryConfig(rerank="none", top_k=5, verify_max_blocks=1)).pose
    assert partial is not None and partial.mode == "shortlist" and not partial.verified  # the map not searched whole
    plain = pipe.run(Query(xyz=xyz), QueryConfig(rerank="none", top_k=5, verify=False))
    assert plain.pose is None and plain.estimate is not None
    np.testing.assert_allclose(plain.estimate.xy, res.estimate.xy)  # the retrieval estimate is verification-free


def test_pipeline_prior_mode_and_a_scan_from_elsewhere():
    ndsm, boxes = town(22)
    sensor = (ORIGIN[0] + 160.0, ORIGIN[1] + 240.0)
    # box towns are alike (rectangles everywhere): thresholds for them, not the synthetic city's card
    cal = Calibration(pose=PoseCalibration(min_score=0.35, min_ratio=1.0, radius_m_90=1.0, heading_deg_90=1.0,
                                           min_cells=200))
    pipe = Pipeline(_town_db(ndsm), _ConstantEmbedder(), calibration=cal)
    prior = GeoPrior(lat=0.2, lon=0.2, radius_m=150.0)  # (ORIGIN + 200, ORIGIN + 200): 57 m from the sensor
    res = pipe.run(Query(xyz=wall_scan(boxes, sensor, -1.2, seed=23)), QueryConfig(rerank="none"), prior)
    assert res.pose is not None and res.pose.mode == "prior" and res.pose.verified
    assert math.hypot(res.pose.easting - sensor[0], res.pose.northing - sensor[1]) < 0.5
    _, elsewhere = town(24)
    out = pipe.run(Query(xyz=wall_scan(elsewhere, sensor, 0.4, seed=25)), QueryConfig(rerank="none"))
    assert out.pose is not None and not out.pose.verified and out.pose.heading_sigma_deg == 180.0


def test_batch_registers_each_scan_as_alone():
    """A batch's scans are preprocessed and registered on several threads, sharing one map cache: each
    pose equals the one the scan gets on its own, in order."""
    ndsm, boxes = town(20)
    places = [(233.0, 171.0, 0.9), (190.0, 230.0, -2.0), (150.0, 260.0, 2.5), (210.0, 190.0, 0.7)]
    scans = [wall_scan(boxes, (ORIGIN[0] + x, ORIGIN[1] + y), yaw, seed=28 + i) for i, (x, y, yaw) in enumerate(places)]
    cal = Calibration(pose=PoseCalibration(min_cells=200))
    cfg = QueryConfig(rerank="none", top_k=5)
    alone = [Pipeline(_town_db(ndsm), _ConstantEmbedder(), calibration=cal).run(Query(xyz=x), cfg).pose
             for x in scans]
    batch = Pipeline(_town_db(ndsm), _ConstantEmbedder(), calibration=cal).run_batch([Query(xyz=x) for x in scans], cfg)
    assert [r.pose for r in batch] == alone and all(p is not None for p in alone)


def test_map_threads_keeps_order_and_the_first_error():
    assert map_threads(lambda v: v * v, list(range(9))) == [v * v for v in range(9)]

    def fail_on_odd(v: int) -> int:
        if v % 2:
            raise ValueError(f"odd {v}")
        return v

    with pytest.raises(ValueError, match="odd 1"):
        map_threads(fail_on_odd, [0, 1, 2, 3])


def test_fast_paths_equal_their_definitions():
    """The exact shortcuts of the registration against what they replace, on seeded random inputs."""
    rng = np.random.default_rng(29)
    xy = rng.uniform(-60, 60, (20000, 2))
    xy = xy[np.hypot(*xy.T) <= 60]
    np.testing.assert_array_equal(_occupied_cells(xy, 0.5, 60.0), np.unique(np.floor(xy / 0.5).astype(np.int64), axis=0))
    spectra = (rng.normal(size=(3, 40, 21)) + 1j * rng.normal(size=(3, 40, 21))).astype(np.complex64)
    np.testing.assert_allclose(_inverse_corner(spectra, (40, 40), (25, 31)),
                               np.fft.irfft2(spectra, s=(40, 40), axes=(1, 2))[:, :25, :31], atol=1e-4)
    for _ in range(50):
        nan = rng.random((int(rng.integers(10, 60)), int(rng.integers(10, 60)))) < rng.uniform(0.05, 0.99)
        if rng.random() < 0.5:
            nan[:, : int(rng.integers(0, nan.shape[1]))] = True
        r = float(rng.uniform(1, 20))
        want = np.zeros(nan.shape, bool) if nan.all() else ndimage.distance_transform_edt(nan) <= r
        np.testing.assert_array_equal(_known(nan, r), want)
    ring = np.ones((3, 3), np.int32)
    ring[1, 1] = 0
    for _ in range(100):
        a = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40)))) < rng.random()
        for n in (1, 2, 6):
            np.testing.assert_array_equal(_erode_cross(a, n), ndimage.binary_erosion(a, iterations=n, border_value=1))
            np.testing.assert_array_equal(_dilate_cross(a, n), ndimage.binary_dilation(a, iterations=n))
        np.testing.assert_array_equal(_neighbour_count(a), ndimage.convolve(a.astype(np.int32), ring, mode="constant"))
        for f in (1, 2, 3, 6):
            h, w = a.shape
            pad = np.zeros((-(-h // f) * f, -(-w // f) * f), np.float32)
            pad[:h, :w] = a
            want = pad.reshape(pad.shape[0] // f, f, pad.shape[1] // f, f).max(axis=(1, 3))
            np.testing.assert_array_equal(_block_max(a.astype(np.float32), f), want)
