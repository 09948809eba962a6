"""Ensembles of trained networks: the concatenation, the fitted projection, the weights round trip, heading
invariance, and ``agloc model ensemble`` on a tiny data set."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tiny_dataset import make_tiny_dataset

from model.network.config import NetworkConfig, describe, get_config
from model.network.ensemble import EnsembleNetwork, fit_projection
from model.network.model import build_network
from model.network.polar import PolarConfig

GRID = PolarConfig(rings=8, sectors=16, heights_m=(1.0, 5.0), channels=(4, 8, 8))


def _member(name: str, descriptor_dim: int = 12, **grid: object) -> NetworkConfig:
    return dataclasses.replace(get_config("polar"), name=name, descriptor_dim=descriptor_dim,
                               polar=dataclasses.replace(GRID, **grid))


def _ensemble_config(dim: int = 8) -> NetworkConfig:
    return NetworkConfig(name="ens", octree_depth=0, full_depth=0, stem_channels=(), stages=(), feature_depths=(),
                         descriptor_dim=dim, members=(_member("a"), _member("b", ring_pools=1)))


def _cloud(seed: int, n: int = 2048) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(2, n, 3, generator=g) * 2 - 1) * 0.7
    p[..., 2] = torch.rand(2, n, generator=g) * 0.4
    return p


def _built(seed: int = 0, dim: int = 8) -> EnsembleNetwork:
    torch.manual_seed(seed)
    net = build_network(_ensemble_config(dim)).eval()
    assert isinstance(net, EnsembleNetwork)
    with torch.no_grad():
        net.projection.copy_(torch.linalg.qr(torch.randn(24, dim))[0].T)
    return net


def test_concatenation_averages_the_members_cosines() -> None:
    net = _built()
    a, b = _cloud(1), _cloud(2)
    with torch.inference_mode():
        xa, xb = net.concatenated(a), net.concatenated(b)
        cos = [float(F.cosine_similarity(m(a), m(b))[0]) for m in net.members]
        assert xa.shape == (2, 24)
        own = torch.cat([F.normalize(m(a), dim=1) for m in net.members], 1) / math.sqrt(2)  # own occupancies
        assert torch.equal(xa, own)
        np.testing.assert_allclose(xa.norm(dim=1).numpy(), 1.0, atol=1e-6)
        assert float((xa[0] * xb[0]).sum()) == pytest.approx(sum(cos) / 2, abs=1e-5)
        d = net(a)
    assert d.shape == (2, 8)
    np.testing.assert_allclose(d.norm(dim=1).numpy(), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="no patch features"):
        net(a, return_patches=True)


def test_fit_projection_keeps_the_leading_directions() -> None:
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(10, 3)))[0].T  # (3, 10) orthonormal
    raw = rng.normal(size=(200, 3))
    coords = np.linalg.qr(raw - raw.mean(0))[0] * [5.0, 2.0, 1.0]  # uncorrelated, mean 0, variances 25:4:1
    x = coords @ basis + rng.normal(size=10) * 3  # 3-dim data, shifted
    p, share = fit_projection(x, 3)
    assert p.shape == (3, 10) and p.dtype == np.float32
    np.testing.assert_allclose(p @ p.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(np.abs(p @ basis.T), np.eye(3), atol=1e-4)  # the directions, by variance
    assert share == pytest.approx(1.0, abs=1e-9)
    assert (p[np.arange(3), np.abs(p).argmax(1)] > 0).all()
    p2, share2 = fit_projection(x, 2)
    np.testing.assert_array_equal(p2, p[:2])
    assert share2 == pytest.approx(29 / 30, abs=1e-6)
    with pytest.raises(ValueError, match="at least 3 training descriptors"):
        fit_projection(x[:2], 3)
    with pytest.raises(ValueError, match="exceeds the 10"):
        fit_projection(x, 11)


def test_config_round_trip_weights_and_heading_invariance(tmp_path: Path) -> None:
    from model.embed import Embedder, save_model

    cfg = _ensemble_config()
    assert NetworkConfig.from_dict(json.loads(cfg.to_json())) == cfg
    net = _built()
    save_model(net, cfg, tmp_path / "e.safetensors", {"metrics": {}})
    emb = Embedder.load(tmp_path / "e.safetensors", device="cpu")
    assert [m.polar for m in emb.config.members] == [m.polar for m in cfg.members] and emb.descriptor_dim == 8
    assert "members" in emb.card["design"] and "ensemble of 2 networks" in describe(emb.config)
    p = _cloud(3)
    with torch.inference_mode():
        want = net(p).numpy()
    np.testing.assert_allclose(emb.embed(p.numpy()), want, atol=1e-6)
    yaw = 2 * math.pi * 4 / GRID.sectors  # the members' total sector pooling: exactly invariant
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(emb.embed((p @ rot.T).numpy()), want, atol=1e-4)


def test_ensembles_refuse_what_they_cannot_be() -> None:
    one = dataclasses.replace(_ensemble_config(), members=(_member("a"),))
    with pytest.raises(ValueError, match="at least 2 members"):
        build_network(one)
    wide = dataclasses.replace(_ensemble_config(), descriptor_dim=25)
    with pytest.raises(ValueError, match="exceeds the members' 24"):
        build_network(wide)
    nested = dataclasses.replace(_ensemble_config(), members=(_ensemble_config(), _member("c")))
    with pytest.raises(ValueError, match="cannot be ensembles"):
        build_network(nested)


@pytest.fixture(scope="module")
def members(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two untrained polar members (different seeds) saved as models with cards, one with a pose calibration;
    their heights suit the tiny data set, whose z runs from -0.5 (-25 m) up."""
    from model.embed import save_model

    root = tmp_path_factory.mktemp("members")
    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        cfg = _member(f"m{seed}", descriptor_dim=16, heights_m=(-24.0, -20.0))
        card = {"training": {"train_seed": seed, "epochs": 1}, "selected": f"seed {seed}"}
        if seed == 1:
            card["calibration"] = {"pose": {"min_score": 0.3}, "pose_note": "measured on hard88"}
        save_model(build_network(cfg), cfg, root / f"m{seed}.safetensors", card)
        paths.append(root / f"m{seed}.safetensors")
    return paths


def test_build_ensemble_fits_on_training_submaps(members: list[Path], tmp_path: Path) -> None:
    from model.embed import Embedder
    from model.ensemble import EnsembleConfig, build_ensemble, concatenated_descriptors, training_sample

    root = make_tiny_dataset(tmp_path / "ds")
    cfg = EnsembleConfig(name="tiny_ens", sample=10, seed=2, descriptor_dim=16)
    block = build_ensemble(members, root, tmp_path / "ens", cfg, command="agloc model ensemble ...")
    assert (block["sample_aerial"], block["sample_ground"]) == (10, 10) and 0 < block["variance_kept"] <= 1
    emb = Embedder.load(tmp_path / "ens.safetensors", device="cpu")
    card = emb.card
    assert emb.model_hash == block["model_hash"] and emb.name == "tiny_ens" and emb.descriptor_dim == 16
    assert [m["selected"] for m in card["members"]] == ["seed 0", "seed 1"]
    assert card["members"][0]["model_hash"] == Embedder.load(members[0], device="cpu").model_hash
    assert card["calibration"]["pose"] == {"min_score": 0.3} and "m1" in card["calibration"]["pose_note"]
    assert card["ensemble"]["data"] == str(root)
    # the projection is the one fitted on the same training sample (the evaluation sets play no part)
    pts, _, _ = training_sample(root, 10, 2)
    want, _ = fit_projection(concatenated_descriptors(emb.model, pts), 16)
    np.testing.assert_allclose(emb.model.projection.numpy(), want, atol=1e-6)
    # the same inputs give the same bytes; another seed another sample
    again = build_ensemble(members, root, tmp_path / "again", cfg)
    assert again["model_hash"] == block["model_hash"]
    other = build_ensemble(members, root, tmp_path / "other", cfg.model_copy(update={"seed": 3}))
    assert other["model_hash"] != block["model_hash"]
    with pytest.raises(ValueError, match="named twice"):
        build_ensemble([members[0], members[0]], root, tmp_path / "twice", cfg)
    with pytest.raises(ValueError, match="cannot be ensembles"):
        build_ensemble([tmp_path / "ens.safetensors", members[0]], root, tmp_path / "nest", cfg)


def test_cli_model_ensemble(members: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    root = make_tiny_dataset(tmp_path / "ds")
    out = tmp_path / "cli.safetensors"
    argv = ["model", "ensemble", *map(str, members), "--data", str(root), "--out", str(out), "--sample", "8",
            "--name", "cli_ens", "--descriptor-dim", "16", "--threads", "1"]
    assert main(argv) == 0
    block = json.loads(capsys.readouterr().out)
    assert block["weights"] == str(out) and out.is_file() and block["sample_ground"] == 8
    assert main(["model", "info", "--config", "tiny", "--weights", str(out)]) == 0
    info = capsys.readouterr().out
    assert "model cli_ens" in info and "ensemble of m0 (seed 0, 1 epochs), m1 (seed 1, 1 epochs)" in info and "ensemble of 2 networks" in info
    assert main(["model", "ensemble", str(members[0]), "--data", str(root), "--out", str(tmp_path / "x")]) == 2
    assert "at least 2 members" in capsys.readouterr().err
    assert main(["model", "ensemble", *map(str, members), "--data", str(root), "--out", str(tmp_path / "y"),
                 "--sample", "0"]) == 2
    assert "--sample" in capsys.readouterr().err


def test_default_model() -> None:
    """``agloc index`` embeds with the oriented ensemble unless told otherwise."""
    from indexer.index_plan import IndexConfig
    from model.contract import DEFAULT_MODEL

    assert IndexConfig(inputs=["x.laz"], out=Path("s")).model == DEFAULT_MODEL == "polar_ensemble_oriented"


@pytest.mark.parametrize("name", ["polar_ensemble_oriented", "polar_ensemble"])
def test_shipped_ensemble_card(name: str) -> None:
    """A shipped ensemble loads by name, its members are the shipped polar and its named runs, its projection was
    fitted on training cities only, and its card carries what the service and the docs read."""
    from model.embed import Embedder
    from model.estimate import Calibration

    emb = Embedder.load(name, device="cpu")
    card = emb.card
    assert card["model_hash"] == emb.model_hash and isinstance(emb.model, EnsembleNetwork)
    members = card["members"]
    assert len(members) == len(emb.config.members) >= 2 and emb.descriptor_dim == 256
    assert members[0]["model_hash"] == Embedder.load("polar", device="cpu").model_hash
    for m in members:  # every member: a polar network trained without SSL on plan 3, its run's config recorded
        run = m["training"]["train_config"]
        assert run["network"].startswith("polar") and run["ssl"] is False
        assert m["training"]["data_root"].endswith("ds-plan3") and "seed" in run
    assert card["ensemble"]["data"] == "data/ds-plan3" and card["ensemble"]["variance_kept"] > 0.9
    sets = {"va01_heldout", "va02_heldout", "ho_suburban_os128_heldout", "ho_industrial_livox_heldout",
            "ho_large_suburban_os128_heldout"}
    assert sets <= set(card["metrics"])
    trained = {name for m in members for name, c in m["training"]["cities"].items() if c["role"] == "train"}
    assert not trained & {card["metrics"][s]["eval_set"].split()[0] for s in sets}
    cal = Calibration.from_mapping(card["calibration"], "card")
    assert cal.rerank == card["calibration"]["rerank"] and cal.joint_er_k == card["er_k"]["joint_k"]
    assert cal.pose.min_score == card["calibration"]["pose"]["min_score"]
    assert {(card["metrics"][s]["k"], card["metrics"][s]["joint_k"]) for s in sets} == {(card["er_k"]["k"], cal.joint_er_k)}


def test_invariant_ensemble_is_heading_invariant() -> None:
    """``polar_ensemble``, all of whose members pool their sectors, gives a cloud and its yawed copy one descriptor."""
    from model.embed import Embedder

    emb = Embedder.load("polar_ensemble", device="cpu")
    p = _cloud(5).numpy()[:1]
    yaw = 2 * math.pi * 12 / 64  # a multiple of every member's sector pooling (4 of 64 sectors)
    c, s = math.cos(yaw), math.sin(yaw)
    yawed = p @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32).T
    np.testing.assert_allclose(emb.embed(p), emb.embed(yawed), atol=1e-4)


def test_member_weights_fold_into_the_projection(members: list[Path], tmp_path: Path) -> None:
    """Weights scale each member's block: the weighted concatenation's inner product is the weighted mean of the
    members' cosines; the build fits the projection on it and stores it multiplied by the block scales, so the
    unchanged forward pass gives the weighted ensemble. Equal weights are the unweighted ensemble, bit for bit."""
    from model.embed import Embedder
    from model.ensemble import (
        EnsembleConfig,
        block_scales,
        build_ensemble,
        concatenated_descriptors,
        training_sample,
    )

    scales = block_scales((1.0, 3.0), [3, 2])
    np.testing.assert_allclose(scales, np.repeat(np.sqrt([0.5, 1.5]), [3, 2]), rtol=1e-6)
    rng = np.random.default_rng(0)
    f = [F.normalize(torch.from_numpy(rng.standard_normal((2, d))), dim=1).numpy() for d in (3, 2)]
    x = np.concatenate(f, 1) / math.sqrt(2) * scales
    cos = [float(m[0] @ m[1]) for m in f]
    assert float(x[0] @ x[1]) == pytest.approx((cos[0] + 3 * cos[1]) / 4, abs=1e-6)
    assert np.array_equal(block_scales(None, [3, 2]), np.ones(5, np.float32))
    assert np.array_equal(block_scales((2.0, 2.0), [3, 2]), np.ones(5, np.float32))
    with pytest.raises(ValueError, match="3 member weights for 2 members"):
        block_scales((1.0, 1.0, 1.0), [3, 2])

    root = make_tiny_dataset(tmp_path / "ds")
    cfg = EnsembleConfig(name="w_ens", sample=10, seed=2, descriptor_dim=16)
    plain = build_ensemble(members, root, tmp_path / "plain", cfg)
    equal = build_ensemble(members, root, tmp_path / "equal", cfg.model_copy(update={"member_weights": (2.0, 2.0)}))
    assert equal["model_hash"] == plain["model_hash"] and equal["member_weights"] == [2.0, 2.0]
    w = cfg.model_copy(update={"member_weights": (1.0, 3.0)})
    block = build_ensemble(members, root, tmp_path / "weighted", w)
    emb = Embedder.load(tmp_path / "weighted.safetensors", device="cpu")
    assert emb.card["ensemble"]["member_weights"] == [1.0, 3.0] and block["model_hash"] != plain["model_hash"]
    pts, _, _ = training_sample(root, 10, 2)
    s = block_scales((1.0, 3.0), [16, 16])
    want, _ = fit_projection(concatenated_descriptors(emb.model, pts) * s, 16)
    np.testing.assert_allclose(emb.model.projection.numpy(), want * s, atol=1e-6)
    with pytest.raises(ValueError, match="member weights"):
        build_ensemble(members, root, tmp_path / "bad", cfg.model_copy(update={"member_weights": (1.0,)}))


def test_an_oriented_member_turns_alone_under_test_time_rotations(tmp_path: Path) -> None:
    """A member that keeps its sectors needs test-time rotations (``query_rotations``) and so does its ensemble;
    :meth:`EnsembleNetwork.embed_copies` gives it every rotated copy and the invariant member copy 0 only;
    :meth:`EnsembleNetwork.embed_turns` gives the same from one pass where the rotations are whole sectors (8 of
    its 8), the copies serve any other count (16); :func:`model.pipeline.embed_query` embeds an unknown-heading
    query under those rotations even with ``yaw_tta`` 1."""
    from model.embed import Embedder, save_model
    from model.pipeline import InMemoryDatabase, embed_query, embed_rotations, search, yaw_copies

    inv, ori = _member("inv"), _member("ori", sector_pooling="none")
    assert (inv.query_rotations, ori.query_rotations, get_config("polar_oriented").query_rotations) == (1, 8, 16)
    cfg = NetworkConfig(name="mixed", octree_depth=0, full_depth=0, stem_channels=(), stages=(), feature_depths=(),
                        descriptor_dim=8, members=(inv, ori))
    assert cfg.query_rotations == 8 and _ensemble_config().query_rotations == 1
    torch.manual_seed(0)
    net = build_network(cfg).eval()
    with torch.no_grad():
        net.projection.copy_(torch.linalg.qr(torch.randn(24, 8))[0].T)
    save_model(net, cfg, tmp_path / "mixed.safetensors", {})
    emb = Embedder.load(tmp_path / "mixed.safetensors", device="cpu")
    pts = _cloud(5).numpy()
    copies = yaw_copies(pts, 8)
    assert emb.turns_by_shift(8) and not emb.turns_by_shift(16)
    got, by_copies = embed_rotations(emb, pts, 8), emb.embed_copies(copies)
    with torch.inference_mode():
        a = F.normalize(net.members[0](torch.from_numpy(copies[:, 0])), dim=1)
        for r in range(8):
            b = F.normalize(net.members[1](torch.from_numpy(copies[:, r])), dim=1)
            want = F.normalize((torch.cat([a, b], 1) / math.sqrt(2)) @ net.projection.T, dim=1)
            np.testing.assert_allclose(by_copies[:, r], want.numpy(), atol=1e-5)
    np.testing.assert_allclose(got, by_copies, atol=1e-5)
    np.testing.assert_allclose(embed_rotations(emb, pts, 16), emb.embed_copies(yaw_copies(pts, 16)), atol=1e-6)
    assert not np.allclose(got[:, 0], got[:, 1], atol=1e-3)  # the oriented member turns
    db = InMemoryDatabase(got[:, 2].copy())  # a database holding the queries' own third rotation
    turns = embed_query(emb, pts, yaw_tta=1)
    assert turns.shape == (2, 8, 8) and [c.rotation for c in search(db, turns, 2)] == [2, 2]
    np.testing.assert_allclose(turns, got, atol=1e-6)


def test_cli_member_weights(members: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    root = make_tiny_dataset(tmp_path / "ds")
    base = ["model", "ensemble", *map(str, members), "--data", str(root), "--sample", "8", "--descriptor-dim", "16"]
    assert main([*base, "--out", str(tmp_path / "w.safetensors"), "--member-weights", "1, 3"]) == 0
    assert json.loads(capsys.readouterr().out)["member_weights"] == [1.0, 3.0]
    for bad, message in (("1,x", "--member-weights"), ("1,0", "--member-weights"), ("1,2,3", "3 member weights")):
        assert main([*base, "--out", str(tmp_path / "bad"), "--member-weights", bad]) == 2
        assert message in capsys.readouterr().err


def test_shipped_oriented_ensemble_card() -> None:
    """``polar_ensemble_oriented``: the default ensemble's eight members weighted 5 and five ``polar_oriented`` seeds
    weighted 4 (a third of the similarity), queried under 16 rotations (the oriented members alone turn), its
    projection fitted on training cities only, its figures measured under those rotations on cities none of its
    members trained on."""
    from model.embed import Embedder
    from model.estimate import Calibration
    from model.pipeline import embed_rotations

    emb, base = Embedder.load("polar_ensemble_oriented", device="cpu"), Embedder.load("polar_ensemble", device="cpu")
    card = emb.card
    assert card["model_hash"] == emb.model_hash and emb.descriptor_dim == 256 and emb.query_rotations == 16
    assert [m["model_hash"] for m in card["members"][:8]] == [m["model_hash"] for m in base.card["members"]]
    oriented = [m["training"]["train_config"] for m in card["members"][8:]]
    assert [t["network"] for t in oriented] == ["polar_oriented"] * 5 and [t["seed"] for t in oriented] == [0, 1, 2, 3, 4]
    assert {t["augmentation"]["yaw_span_deg"] for t in oriented} == {22.5}
    assert card["ensemble"]["member_weights"] == [5.0] * 8 + [4.0] * 5 and card["ensemble"]["query_rotations"] == 16
    assert card["ensemble"]["data"] == "data/ds-plan3" and card["ensemble"]["variance_kept"] > 0.9
    sets = {"va01_heldout", "va02_heldout", "ho_suburban_os128_heldout", "ho_industrial_livox_heldout",
            "ho_large_suburban_os128_heldout"}
    assert sets <= set(card["metrics"]) and all(card["metrics"][s]["yaw_tta"] == 16 for s in sets)
    trained = {name for m in card["members"] for name, c in m["training"]["cities"].items() if c["role"] == "train"}
    assert not trained & {card["metrics"][s]["eval_set"].split()[0] for s in sets}
    cal = Calibration.from_mapping(card["calibration"], "card")
    assert {(card["metrics"][s]["k"], card["metrics"][s]["joint_k"]) for s in sets} == {(card["er_k"]["k"], cal.joint_er_k)}
    p = _cloud(5).numpy()[:1]
    yaw = 2 * math.pi * 3 / 16  # three steps of the test-time rotations: the same set of descriptors, shifted
    c, s = math.cos(yaw), math.sin(yaw)
    yawed = p @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32).T
    turns, turned = embed_rotations(emb, p, 16)[0], embed_rotations(emb, yawed, 16)[0]
    np.testing.assert_allclose(np.roll(turned, 3, axis=0), turns, atol=2e-3)
    assert float(turns[0] @ turns[8]) < 0.999  # the oriented member does turn
