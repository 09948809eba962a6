"""tools/card_metrics.py: the figures of ``agloc eval`` runs written into a model card (metrics or ablation)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def _results(folder: Path, model_hash: str, set_name: str, ar1: float) -> Path:
    curve = [min(1.0, ar1 + 0.01 * i) for i in range(25)]
    method = {"AR@1": ar1, "AR@5": curve[4], "AR@1%": 0.9, "mAP": 0.2, "curve": curve,
              "chance_AR@1": 0.05, "chance_AR@5": 0.2}
    run = {"eval_set_name": set_name, "heading": "unknown", "k": 2, "joint_k": 10, "n_queries": 20, "n_database": 49,
           "methods": {"initial": method}}
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"model_hash": model_hash, "runs": {"r": run}}))
    return folder


def test_metrics_and_ablation(tmp_path: Path, repo_script) -> None:  # noqa: ANN001
    tool = repo_script("tools/card_metrics.py")
    card = tmp_path / "m.json"
    card.write_text(json.dumps({"model_hash": "a" * 64, "metrics": {"old": 1}, "ablation": {"x": {}}}))
    mine = _results(tmp_path / "e0", "a" * 64, "va01 (held-out city)", 0.5)
    other = _results(tmp_path / "e1", "b" * 64, "va01 (held-out city)", 0.25)
    assert tool.main([str(card), str(mine), "--note", "agloc eval m"]) == 0
    c = json.loads(card.read_text())
    assert c["metrics"]["note"] == "agloc eval m" and "old" not in c["metrics"]
    assert c["metrics"]["va01_heldout"]["initial"]["AR@1"] == 0.5
    assert c["metrics"]["va01_heldout"]["initial"]["AR@20"] == pytest.approx(0.69)
    assert (c["metrics"]["va01_heldout"]["k"], c["metrics"]["va01_heldout"]["joint_k"]) == (2, 10)
    with pytest.raises(SystemExit, match="the card is"):
        tool.main([str(card), str(other), "--note", "n"])  # another model's figures are not the card's metrics
    assert tool.main([str(card), str(other), "--note", "arm b", "--ablation", "arm_b"]) == 0
    c = json.loads(card.read_text())
    assert c["ablation"]["arm_b"] == {"metrics": {"va01_heldout": c["ablation"]["arm_b"]["metrics"]["va01_heldout"]},
                                      "model_hash": "b" * 64, "note": "arm b"}
    assert c["ablation"]["arm_b"]["metrics"]["va01_heldout"]["initial"]["AR@1"] == 0.25
    assert c["ablation"]["x"] == {} and c["metrics"]["va01_heldout"]["initial"]["AR@1"] == 0.5
    with pytest.raises(SystemExit, match="other than the card"):
        tool.main([str(card), str(mine), "--note", "n", "--ablation", "self"])
