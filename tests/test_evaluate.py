"""Evaluation on a tiny data set: the metrics dict, the figures, k selection and the model card."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
from test_train import make_tiny_dataset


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

    r = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, seed=1, out_dir=tmp_path, tag="hc")
    assert r["eval_set"] == 1 and r["n_queries"] == 20 and r["n_database"] == 49
    assert set(r["methods"]) == {"initial", "er_single", "er_joint", "kr", "alpha_qe", "superglobal", "ecn"}
    for m in r["methods"].values():
        for key in ("AR@1", "AR@5", "AR@1%", "mAP", "AR@1_25m", "AR@1_50m"):
            assert 0.0 <= m[key] <= 1.0
        assert len(m["curve"]) == 25 and m["AR@5"] >= m["AR@1"]
    est = r["estimate"]
    assert est["coverage_at_radius"] >= 0.9 and est["radius_m_90"] >= 0
    for f in r["figures"].values():
        assert Path(f).is_file() and Path(f).stat().st_size > 1000
    assert (tmp_path / "hc.json").is_file()
    # same seed -> same rotated queries -> same numbers; aligned differs in the heading label only
    r2 = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, seed=1, baselines=False)
    assert r2["methods"]["er_joint"]["mAP"] == r["methods"]["er_joint"]["mAP"]
    a = evaluate(HandcraftedEmbedder(), tiny_root, eval_set="heldout", k=5, rotate_queries=False, baselines=False)
    assert a["heading"].startswith("aligned")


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


def test_run_full_eval_writes_card(tiny_root: Path, tmp_path: Path) -> None:
    from model.embed import save_model
    from model.evaluate import run_full_eval
    from model.network.config import get_config
    from model.network.model import RetrievalModel

    torch.manual_seed(0)
    cfg = get_config("tiny")
    save_model(RetrievalModel(cfg), cfg, tmp_path / "m.safetensors", {"metrics": {}})
    s = run_full_eval(str(tmp_path / "m.safetensors"), tiny_root, out_dir=tmp_path / "ev", k="auto", k_grid=[3, 5],
                      baselines=False, also_within=True, write_card=True, device="cpu")
    assert s["k"] in (3, 5) and s["k_selection"]["set"].startswith("tiny")
    assert {"heldout_unknown_heading", "heldout_unknown_heading_handcrafted", "within0"} <= set(s["runs"])
    card = json.loads((tmp_path / "m.json").read_text())
    cal = card["calibration"]
    assert cal["n_queries"] == 20 and cal["coverage"] >= 0.9 and "radius_m_90" in cal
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
