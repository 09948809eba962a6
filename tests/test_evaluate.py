"""Evaluation on a tiny data set: the metrics dict, the figures, k selection and the model card."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
from tiny_dataset import make_tiny_dataset


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tinyeval") / "ds")


def test_rank_category_and_auroc() -> None:
    from model.evaluate import auroc, rank_category

    assert rank_category(np.array([1, 2, 5, 6, 25, 26, 0, -1])).tolist() == [0, 1, 1, 2, 5, 6, 6, -1]
    assert auroc(np.array([0.9, 0.8, 0.1]), np.array([True, True, False])) == 1.0
    assert auroc(np.array([0.5, 0.5]), np.array([True, False])) == 0.5
    assert auroc(np.array([0.5]), np.array([True])) is None


def test_evaluate_handcrafted(tiny_root: Path, tmp_path: Path) -> None:
    from model.evaluate import evaluate
    from model.handcrafted import HandcraftedEmbedder

    data_before = _tree_digest(tiny_root)
    r = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, seed=1, out_dir=tmp_path, tag="hc")
    assert r["eval_set"] == 1 and r["n_queries"] == 20 and r["n_database"] == 49
    assert set(r["methods"]) == {"initial", "er_single", "er_joint", "kr", "alpha_qe", "superglobal", "ecn"}
    for m in r["methods"].values():
        # the recalls are the per-query first-hit ranks counted (queries without a positive left out)
        first = np.array(m["first_hit"])
        first = first[first >= 0]
        assert len(first) > 0 and len(m["curve"]) == 25
        for n in (1, 5, 25):
            assert m[f"AR@{n}"] == pytest.approx(np.mean((first >= 1) & (first <= n)))
        assert m["curve"] == sorted(m["curve"]) and m["curve"][0] == m["AR@1"]
    est, errors = r["estimate"], np.array(r["per_query"]["error_m"])
    # the 90 % radius is the smallest per-query error covering 90 % of them; its coverage is counted on them
    assert est["radius_m_90"] == pytest.approx(min(e for e in errors if np.mean(errors <= e) >= 0.9), abs=0.01)
    assert est["coverage_at_radius"] == pytest.approx(np.mean(errors <= est["radius_m_90"] + 1e-9))
    assert est["median_error_m"] == pytest.approx(np.median(errors), abs=0.01)
    for f in r["figures"].values():
        assert Path(f).is_file() and Path(f).stat().st_size > 1000
    assert (tmp_path / "hc.json").is_file()
    # same seed -> same rotated queries -> same numbers, bit for bit (not only er_joint's mAP: the
    # message then says whether the descriptors, the cosine ranking or only ER differ); aligned
    # differs in the heading label only
    r2 = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, seed=1, baselines=False)
    # both calls must have read the same bytes: a data set changed under the test is a different failure
    # from a nondeterministic evaluation. A first run on a fresh machine once moved er_joint's mAP by 0.01:
    # MKL documents bitwise-reproducible GEMM only for inputs aligned to 64 bytes on AVX-512 machines, and
    # numpy's arrays are 16-byte aligned wherever the heap puts them, so the re-rankers multiply
    # torch-allocated copies (model.rerank.knn.aligned; tests/test_rerank.py pins it)
    assert _tree_digest(tiny_root) == data_before, "the data set's files changed during the test"
    assert r2["methods"]["er_joint"]["mAP"] == r["methods"]["er_joint"]["mAP"], _differences(r, r2)
    assert not _differences(r, r2), _differences(r, r2)
    a = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, rotate_queries=False, baselines=False)
    assert a["heading"].startswith("aligned")


def test_evaluate_estimates_with_the_pipeline_rerank(tiny_root: Path) -> None:
    from model.evaluate import EvalConfig, evaluate, pipeline_rerank
    from model.handcrafted import HandcraftedEmbedder

    cache: dict = {}
    er = evaluate(HandcraftedEmbedder(), tiny_root, k=5, seed=1, baselines=False, cache=cache)
    cos = evaluate(HandcraftedEmbedder(), tiny_root, k=5, seed=1, baselines=False, cache=cache, rerank="none")
    assert (er["rerank"], cos["rerank"]) == ("er", "none") and "re-ranked by none" in cos["estimate"]["method"]
    # the rankings do not depend on it; the estimate's rank-1 flags follow the pipeline's answers
    assert cos["methods"]["er_single"]["first_hit"] == er["methods"]["er_single"]["first_hit"]
    for r, m in ((er, "er_single"), (cos, "initial")):
        assert r["per_query"]["rank1_correct"] == [h == 1 for h in r["methods"][m]["first_hit"]]
    assert er["per_query"]["rank1_correct"] != cos["per_query"]["rank1_correct"]

    class Card:
        card = {"calibration": {"radius_m_90": 50.0, "rerank": "none"}}

    assert pipeline_rerank(EvalConfig(), Card()) == "none" and pipeline_rerank(EvalConfig(), object()) == "er"
    assert pipeline_rerank(EvalConfig(rerank="alpha_qe"), Card()) == "alpha_qe"


def test_one_cache_serves_two_data_sets(tiny_root: Path, tmp_path: Path) -> None:
    import shutil

    from model.evaluate import evaluate
    from model.handcrafted import HandcraftedEmbedder

    other = tmp_path / "other"
    shutil.copytree(tiny_root, other)
    db = sorted(other.glob("umd/held_aerial/*/*.bin"))
    for a, b in zip(db[:5], db[5:10], strict=True):  # another set 1: five database submaps replaced by others
        shutil.copyfile(b, a)
    alone = evaluate(HandcraftedEmbedder(), other, k=5, seed=1, baselines=False, plots=False)
    cache: dict = {}
    first = evaluate(HandcraftedEmbedder(), tiny_root, k=5, seed=1, baselines=False, plots=False, cache=cache)
    shared = evaluate(HandcraftedEmbedder(), other, k=5, seed=1, baselines=False, plots=False, cache=cache)
    assert shared["methods"]["initial"] == alone["methods"]["initial"]  # the second root's own submaps
    assert shared["methods"]["initial"] != first["methods"]["initial"]  # the two sets do rank differently


def _tree_digest(root: Path) -> str:
    """sha256 over every file under ``root`` (relative path and bytes, in sorted path order)."""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


REPRODUCIBLE_METHODS: tuple[str, ...] = ("initial", "er_single", "er_joint")
"""The rankings every :func:`model.evaluate.evaluate` call computes (the baselines are optional)."""


def _reproducible_part(result: dict) -> dict:
    """What two ``evaluate`` calls on the same data, seed and k must agree on bit for bit: the rankings of
    :data:`REPRODUCIBLE_METHODS` (metrics, curves, per-query first hits), the estimate figures and the
    per-query lists (density ratios at full precision: they change with any bit of the descriptors).
    Timings, paths, tags and baselines are left out. JSON-normalised (what ``<tag>.json`` holds)."""
    part = {"methods": {m: result["methods"][m] for m in REPRODUCIBLE_METHODS},
            "estimate": result["estimate"], "per_query": result["per_query"]}
    return json.loads(json.dumps(part))


def _differences(a: dict, b: dict, limit: int = 8) -> str:
    """Where :func:`_reproducible_part` of two results differs ('' when equal; NaN equals NaN): the parts
    that differ, then the first ``limit`` values, e.g. ``methods.er_joint.first_hit[3]: 1 != 2``. A
    difference in ``methods.initial`` or ``per_query.density_ratio`` (cosine search) means the descriptors
    or the data read differ; one only in the ER rows means the re-ranking does."""
    diffs: list[tuple[str, str]] = []

    def walk(x: object, y: object, path: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for key in [*x, *(k for k in y if k not in x)]:
                walk(x.get(key, "<missing>"), y.get(key, "<missing>"), f"{path}.{key}" if path else str(key))
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                walk(u, v, f"{path}[{i}]")
        elif isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            return
        elif x != y or type(x) is not type(y):
            head = path.split("[")[0].split(".")
            diffs.append((".".join(head[:1] if head[0] == "estimate" else head[:2]), f"{path}: {x!r} != {y!r}"))

    walk(_reproducible_part(a), _reproducible_part(b), "")
    if not diffs:
        return ""
    parts = list(dict.fromkeys(p for p, _ in diffs))
    return f"{len(diffs)} values differ, in {', '.join(parts)}; first: " + "; ".join(d for _, d in diffs[:limit])


_FRESH_PROCESS_EVAL = """
import json, sys
from pathlib import Path
import torch
from model.evaluate import evaluate
from model.handcrafted import HandcraftedEmbedder
root, out = sys.argv[1], Path(sys.argv[2])
evaluate(HandcraftedEmbedder(), root, eval_set="heldout", k=5, seed=1, out_dir=out, tag="first")
second = evaluate(HandcraftedEmbedder(), root, eval_set="heldout", k=5, seed=1, baselines=False)
(out / "second.json").write_text(json.dumps(second))
(out / "threads.json").write_text(json.dumps(torch.get_num_threads()))
"""


def _fresh_process_eval(tiny_root: Path, tmp_path: Path, name: str, **env_over: str) -> tuple[dict, dict, int]:
    """``test_evaluate_handcrafted``'s two calls as a brand-new machine makes them: a fresh interpreter with an
    empty HOME (no matplotlib font cache, no XDG caches) and an empty temp dir, plus ``env_over``. Returns the
    first call's and the second call's results (as ``<tag>.json`` holds them) and the child's torch threads."""
    home, out = tmp_path / f"{name}_home", tmp_path / name
    env = dict(os.environ, HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"), XDG_CONFIG_HOME=str(home / ".config"),
               MPLCONFIGDIR=str(home / ".config" / "matplotlib"), TMPDIR=str(tmp_path / f"{name}_tmp"), **env_over)
    for d in (home, tmp_path / f"{name}_tmp"):
        d.mkdir()
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _FRESH_PROCESS_EVAL, str(tiny_root), str(out)],
                          cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    first, second, threads = (json.loads((out / f).read_text()) for f in ("first.json", "second.json", "threads.json"))
    return first, second, threads


@pytest.mark.slow
def test_evaluate_is_independent_of_process_history(tiny_root: Path, tmp_path: Path) -> None:
    """``test_evaluate_handcrafted``'s two calls as a brand-new machine makes them (a fresh interpreter,
    empty HOME: no matplotlib font cache, no XDG caches, an empty temp dir) equal each other and, bit for
    bit, a call made in this process after other evaluations and test modules ran (issue 13: that test
    once flipped on a fresh machine's first ``make test``)."""
    from model.evaluate import evaluate
    from model.handcrafted import HandcraftedEmbedder

    first, second, _ = _fresh_process_eval(tiny_root, tmp_path, "fresh")
    assert not _differences(first, second), "fresh process, first vs second call: " + _differences(first, second)
    here = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, seed=1, baselines=False)
    assert not _differences(first, here), "fresh process vs this process: " + _differences(first, here)


@pytest.mark.slow
def test_evaluate_is_independent_of_hash_seed_and_threads(tiny_root: Path, tmp_path: Path) -> None:
    """Two fresh interpreters that differ in what else a first run can differ in besides the data: the
    string-hash order (``PYTHONHASHSEED`` 0 vs 4242: set and dict-of-str iteration) and the OpenMP / MKL /
    torch thread count (1 vs 2: how reductions and GEMMs are split). Every ranking, estimate and per-query
    figure of both calls agrees bit for bit across them (issue 13). The child's thread count is checked, so
    the variation is real and not swallowed by a fixed setting."""
    one, one_second, t1 = _fresh_process_eval(tiny_root, tmp_path, "seed0_t1", PYTHONHASHSEED="0",
                                              OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    two, two_second, t2 = _fresh_process_eval(tiny_root, tmp_path, "seed4242_t2", PYTHONHASHSEED="4242",
                                              OMP_NUM_THREADS="2", MKL_NUM_THREADS="2")
    assert (t1, t2) == (1, 2)
    for a, b, what in ((one, one_second, "1 thread, first vs second call"),
                       (two, two_second, "2 threads, first vs second call"),
                       (one, two, "PYTHONHASHSEED 0 / 1 thread vs 4242 / 2 threads")):
        assert not _differences(a, b), f"{what}: " + _differences(a, b)


def test_er_single_matches_reference_for_one_query() -> None:
    from model.evaluate import er_single_distances
    from model.rerank import expanded_reciprocal

    rng = np.random.default_rng(0)
    fd = rng.normal(size=(40, 16)).astype(np.float32)
    fq = (fd[:3] + 0.3 * rng.normal(size=(3, 16))).astype(np.float32)
    d = er_single_distances(fq, fd, k=5, shortlist=10)
    for i in range(3):
        ref = expanded_reciprocal(fq[i : i + 1], fd, 5)[0]
        short = np.argsort(d[i])[:10]
        assert np.allclose(d[i, short], ref[short], atol=1e-5)
        assert (np.delete(d[i], short) > 9).all()


def test_eval_estimates_are_the_pipeline_order() -> None:
    """The eval ranks its (Q, M) matrix with ties by row; the pipeline's order must be that ranking, so the
    eval's estimate figures describe what the service answers (duplicate rows make d_final ties)."""
    from model.evaluate import answer_estimates, answers_distances, position_estimates, single_query_answers

    rng = np.random.default_rng(3)
    base = rng.normal(size=(20, 16)).astype(np.float32)
    fd = np.concatenate([base, base[:8]])  # rows 20..27 duplicate rows 0..7: exact ties
    d_xy = rng.uniform(0, 400, size=(len(fd), 2))
    fq = (fd[[1, 4, 9, 13]] + 0.2 * rng.normal(size=(4, 16))).astype(np.float32)
    q_xy = d_xy[[1, 4, 9, 13]] + 5.0
    answers = single_query_answers(fq, fd, 4, shortlist=12, centers=d_xy)
    dist = answers_distances(answers, len(fd))
    assert all(len(c.rows) == 12 for c, _ in answers) and (np.sort(dist, axis=1)[:, 12:] > 9).all()
    assert any(len(np.unique(c.distance)) < len(c.distance) for c, _ in answers)  # ties present
    a, m = answer_estimates(answers, d_xy, q_xy), position_estimates(dist, d_xy, q_xy, shortlist=12)
    for key in ("error_m", "rank1_error_m", "confidence", "n_support"):
        assert np.array_equal(a[key], m[key]), key


def test_run_full_eval_writes_card(tiny_root: Path, tmp_path: Path) -> None:
    from model.embed import save_model
    from model.evaluate import EvalConfig, run_full_eval
    from model.network.config import get_config
    from model.network.model import RetrievalModel

    torch.manual_seed(0)
    cfg = get_config("tiny")
    pose = {"min_score": 0.3, "min_ratio": 1.1, "radius_m_90": 0.5, "heading_deg_90": 0.5}
    save_model(RetrievalModel(cfg), cfg, tmp_path / "m.safetensors",
               {"metrics": {}, "calibration": {"radius_m_90": 1.0, "rerank": "none", "pose": pose}})
    config = EvalConfig(er_k="auto", er_k_grid=(3, 5), baselines=False, also_within=True, write_card=True)
    before = torch.get_num_threads()
    inside = 1 if before != 1 else 2
    s = run_full_eval(str(tmp_path / "m.safetensors"), tiny_root, tmp_path / "ev", config, threads=inside,
                      device="cpu")
    assert torch.get_num_threads() == before  # the thread setting is the call's, restored after it
    saved = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert saved["run"] == s["run"] == {"threads": inside, "device": "cpu"}
    assert EvalConfig.from_recorded(saved["config"]) == config  # the config is recorded, and reads back
    assert s["k"] in (3, 5) and s["k_selection"]["set"].startswith("tiny")
    assert {"heldout_unknown_heading", "heldout_unknown_heading_handcrafted", "within0"} <= set(s["runs"])
    card = json.loads((tmp_path / "m.json").read_text())
    cal = card["calibration"]
    assert cal["n_queries"] == 20 and cal["coverage"] >= 0.9 and "radius_m_90" in cal
    # the card's re-ranker was the pipeline's and is recorded again; the registration's thresholds are kept
    assert cal["rerank"] == s["rerank"] == s["runs"]["heldout_unknown_heading"]["rerank"] == "none"
    assert cal["pose"] == pose and cal["radius_m_90"] != 1.0
    scores = {str(t["k"]): t["score"] for t in s["k_selection"]["table"]}
    joint_scores = {str(t["k"]): t["joint_score"] for t in s["k_selection"]["table"]}
    assert card["er_k"] == {"k": s["k"], "chosen_on": s["k_selection"]["set"], "criterion": s["k_selection"]["criterion"],
                            "scores": scores, "joint_k": s["joint_k"], "joint_criterion": s["k_selection"]["joint_criterion"],
                            "joint_scores": joint_scores} and set(scores) == set(joint_scores) == {"3", "5"}
    # joint ER's k is chosen apart, measured at it, and the batch endpoint reads it from the calibration
    assert s["joint_k"] == s["k_selection"]["joint_k"] == cal["joint_er_k"] in (3, 5)
    assert s["runs"]["heldout_unknown_heading"]["joint_k"] == s["joint_k"]
    assert "heldout_unknown_heading" in card["metrics"] and "out_of_area" in s
    # the out-of-area test: calibrated on the held-out city, measured on its split and the other city
    area = s["out_of_area"]
    assert cal["density_k"] == 20 and cal["max_density_ratio"] == area["max_density_ratio"]
    assert cal["max_density_ratio"] is None or cal["max_density_ratio"] > 0
    assert area["split"]["n_outside"] > 0 and area["split"]["folds"] and "other_city" in area
    head = s["runs"]["heldout_unknown_heading"]["estimate"]
    assert head["max_density_ratio"] == cal["max_density_ratio"]
    assert "out-of-area test" in (tmp_path / "ev" / "table.txt").read_text()
    assert (tmp_path / "ev" / "results.json").is_file() and (tmp_path / "ev" / "table.txt").is_file()


# -- EvalConfig and the agloc eval options ----------------------------------------------------------------


@pytest.mark.parametrize(("field", "value", "message"), [
    ("eval_set", -1, "must be 'heldout', 'within' or a set index >= 0, got -1"),
    ("eval_set", "elsewhere", "must be 'heldout', 'within' or a set index >= 0, got 'elsewhere'"),
    ("er_k", 0, "must be 'auto' or an integer >= 1, got 0"),
    ("er_k", "best", "must be 'auto' or an integer >= 1, got 'best'"),
    ("er_k", 2.5, "must be 'auto' or an integer >= 1, got 2.5"),
    ("er_k_grid", (), "at least 1 item"),
    ("er_k_grid", (5, 0), "greater than or equal to 1"),
    ("er_k_grid", "5,x", "valid integer"),
    ("seed", -1, "greater than or equal to 0"),
    ("yaw_tta", 0, "greater than or equal to 1"),
    ("yaw_tta", 17, "less than or equal to 16"),
    ("outside_margin_m", 0.0, "greater than 0"),
    ("outside_margin_m", float("nan"), "finite number"),
    ("threads", 2, "Extra inputs are not permitted"),  # a run control, not part of the config
])
def test_eval_config_rejects(field: str, value: object, message: str) -> None:
    from pydantic import ValidationError

    from model.evaluate import EvalConfig

    with pytest.raises(ValidationError) as err:
        EvalConfig(**{field: value})
    assert [e["loc"][0] for e in err.value.errors()] == [field]  # one error, naming the field
    assert message in str(err.value)


def test_eval_config_spellings_and_record() -> None:
    from pydantic import ValidationError

    from model.evaluate import EVAL_CONFIG_FORMAT, EvalConfig

    c = EvalConfig()
    assert (c.eval_set, c.er_k, c.er_k_grid, c.rotate, c.yaw_tta, c.outside_margin_m) == (
        "heldout", "auto", (5, 10, 20, 30), True, 1, 150.0)
    assert EvalConfig(eval_set="held-out") == EvalConfig(eval_set="test") == c
    assert EvalConfig(eval_set="2", er_k="10", er_k_grid="3, 5,") == EvalConfig(eval_set=2, er_k=10, er_k_grid=[3, 5])
    with pytest.raises(ValidationError):
        c.seed = 3  # type: ignore[misc]  # frozen
    rec = EvalConfig(er_k=7, both=True).recorded()
    assert rec["format"] == EVAL_CONFIG_FORMAT and rec["er_k_grid"] == [5, 10, 20, 30]
    assert EvalConfig.from_recorded(json.loads(json.dumps(rec))) == EvalConfig(er_k=7, both=True)
    with pytest.raises(ValueError, match="not an agloc-eval-config"):
        EvalConfig.from_recorded({**rec, "format": "agloc-eval-config-v0"})


def _eval_args(*argv: str) -> object:
    import argparse

    from model.commands import configure_eval

    p = argparse.ArgumentParser()
    configure_eval(p)
    return p.parse_args(["small", "--data", "DATA", "--out", "OUT", *argv])


def test_select_k_scores_the_mean_over_its_sets(tiny_root: Path) -> None:
    from model.evaluate import select_k
    from model.handcrafted import HandcraftedEmbedder

    emb, cache, ks = HandcraftedEmbedder(), {}, [2, 3, 5]
    chosen, table = select_k(emb, [(tiny_root, 0), (tiny_root, 1)], ks, seed=1, cache=cache)
    alone = [select_k(emb, [(tiny_root, i)], ks, seed=1, cache=cache)[1] for i in (0, 1)]
    for row, r0, r1 in zip(table, *alone, strict=True):
        assert row["k"] == r0["k"] == r1["k"] and row["sets"] == r0["sets"] + r1["sets"]
        assert [t["eval_set"] for t in row["sets"]] == ["tiny (within-city: traj1)", "held (held-out city)"]
        for key, method in (("score", "er_single"), ("joint_score", "er_joint")):
            for one in (r0, r1):  # one set's score is its ER AR@1 + mAP; two sets' is their mean
                er = one["sets"][0][method]
                assert one[key] == pytest.approx(er["AR@1"] + er["mAP"], abs=1e-4)
            assert row[key] == pytest.approx((r0[key] + r1[key]) / 2, abs=1e-4)
    for key, k in (("score", chosen.single), ("joint_score", chosen.joint)):  # each k by its own re-ranking
        best = max(t[key] for t in table)
        assert k == min(t["k"] for t in table if t[key] == best)  # the highest mean; the smaller k on a tie


def test_joint_er_is_measured_at_its_own_k(tiny_root: Path) -> None:
    from model.evaluate import evaluate
    from model.handcrafted import HandcraftedEmbedder

    emb, cache = HandcraftedEmbedder(), {}
    run = {k: evaluate(emb, tiny_root, eval_set=1, k=k, baselines=False, cache=cache, plots=False) for k in (2, 5)}
    both = evaluate(emb, tiny_root, eval_set=1, k=2, joint_k=5, baselines=False, cache=cache, plots=False)
    assert run[2]["methods"]["er_joint"]["first_hit"] != run[5]["methods"]["er_joint"]["first_hit"]  # k matters here
    assert both["methods"]["er_joint"] == run[5]["methods"]["er_joint"]
    assert both["methods"]["er_single"] == run[2]["methods"]["er_single"]
    assert (both["k"], both["joint_k"], run[2]["joint_k"]) == (2, 5, 2)


def test_eval_chooses_k_on_the_sets_it_is_given(tiny_root: Path, tmp_path: Path) -> None:
    from model.evaluate import EvalConfig, run_full_eval

    config = EvalConfig(er_k="auto", er_k_grid=(2, 5), er_k_on=(f"{tiny_root}:within", str(tiny_root)),
                        baselines=False, handcrafted=False)
    s = run_full_eval("scancontext", tiny_root, tmp_path / "ev", config, threads=1)
    sel = s["k_selection"]
    assert sel["set"] == "tiny (within-city: traj1); held (held-out city)" and s["k"] == sel["k"] in (2, 5)
    assert [len(t["sets"]) for t in sel["table"]] == [2, 2]


def test_eval_cli_builds_the_api_config() -> None:
    from model.commands import eval_config_from_args
    from model.evaluate import EvalConfig

    assert eval_config_from_args(_eval_args()) == EvalConfig()  # the CLI's defaults are the config's
    args = _eval_args("--eval-set", "2", "--k", "10", "--k-grid", "3,7", "--aligned", "--both", "--seed", "4",
                      "--yaw-tta", "8", "--no-baselines", "--no-handcrafted", "--also-within",
                      "--outside-margin", "120", "--write-card")
    want = EvalConfig(eval_set=2, er_k=10, er_k_grid=(3, 7), rotate=False, both=True, seed=4, yaw_tta=8,
                      baselines=False, handcrafted=False, also_within=True, outside_margin_m=120.0, write_card=True)
    assert eval_config_from_args(args) == want
    on = eval_config_from_args(_eval_args("--er-k-on", "data/a:0", "--er-k-on", "data/b"))
    assert on == EvalConfig(er_k="auto", er_k_on=("data/a:0", "data/b"))
    assert eval_config_from_args(_eval_args("--er-k", "2", "--er-k-joint", "10")) == EvalConfig(er_k=2, er_k_joint=10)
    for bad in (["--threads", "0"], ["--seed", "x"], ["--yaw-tta", "two"]):  # argparse rejects these itself
        with pytest.raises(SystemExit):
            _eval_args(*bad)


@pytest.mark.parametrize(("argv", "message"), [
    (["--er-k", "0"], "--er-k: must be 'auto' or an integer >= 1, got '0'"),
    (["--k-grid", "5,x"], "--er-k-grid: Input should be a valid integer"),
    (["--eval-set", "x"], "--eval-set: must be 'heldout', 'within' or a set index >= 0, got 'x'"),
    (["--yaw-tta", "0"], "--yaw-tta: Input should be greater than or equal to 1"),
    (["--yaw-tta", "17"], "--yaw-tta: Input should be less than or equal to 16"),
    (["--seed=-1"], "--seed: Input should be greater than or equal to 0"),
    (["--outside-margin", "0"], "--outside-margin: Input should be greater than 0"),
    (["--er-k-joint", "0"], "--er-k-joint: Input should be greater than or equal to 1"),
    # these fit the config but not the data set: run_full_eval refuses them before writing anything
    (["--eval-set", "9"], "--eval-set: evaluation set 9 does not exist (2 sets)"),
    (["--eval-set", "within", "--k", "auto"], "--er-k: 'auto' needs a within-city evaluation set"),
    (["--er-k", "5", "--er-k-on", "{data}:0"], "the sets that choose ER's k (er_k_on, --er-k-on) need er_k 'auto'"),
    (["--er-k-on", "{data}:5"], "--er-k-on: {data}:5: evaluation set 5 does not exist (2 sets)"),
    (["--er-k-on", "{data}/none:0"], "--er-k-on: {data}/none:0: {data}/none: no such data-set folder"),
])
def test_eval_cli_rejects_invalid_options(argv: list[str], message: str, tiny_root: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    from model.commands import run_eval

    args = _eval_args(*(a.format(data=tiny_root) for a in argv))
    message = message.format(data=tiny_root)
    args.data, args.out = str(tiny_root), str(tmp_path / "ev")
    before = torch.get_num_threads()
    args.threads = 1 if before != 1 else 2
    assert run_eval(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()  # nothing written
    assert torch.get_num_threads() == before  # restored on the way out of the error too
