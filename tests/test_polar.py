"""The polar plan-view network: its occupancy grid, heading invariance and weights round trip (its training:
``test_train.py``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from model.network.config import NetworkConfig, get_config
from model.network.model import build_network
from model.network.polar import PolarConfig, PolarNetwork, polar_occupancy


def _cloud(seed: int, n: int = 4096) -> torch.Tensor:
    """``(1, n, 3)`` random points in the unit square, z from 0 to 0.4 (0 to 20 m)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(1, n, 3, generator=g) * 2 - 1
    p[..., 2] = torch.rand(1, n, generator=g) * 0.4
    return p


def _rotated(points: torch.Tensor, yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ rot.T


def test_occupancy_cells_and_channels() -> None:
    cfg = PolarConfig(rings=8, sectors=16, heights_m=(1.0, 5.0), channels=(4, 8))
    # r 0.3 -> ring 2; azimuth 100 degrees -> sector 4 (22.5 degrees each); z 2 m -> channel 0 only
    a = math.radians(100.0)
    pts = torch.tensor([[[0.3 * math.cos(a), 0.3 * math.sin(a), 2.0 / 50],
                         [-0.5, 0.0, 7.0 / 50],   # r 0.5 -> ring 4, azimuth 180 -> sector 8, both channels
                         [0.0, -0.95, 0.5 / 50],  # below the lowest height: nowhere
                         [0.9, 0.9, 8.0 / 50]]])  # outside the disc: nowhere
    occ = polar_occupancy(pts, cfg)
    assert occ.shape == (1, 2, 8, 16)
    assert occ[0, 0, 2, 4] == 1 and occ[0, 1, 2, 4] == 0
    assert occ[0, 0, 4, 8] == 1 and occ[0, 1, 4, 8] == 1
    assert float(occ.sum()) == 3.0


@pytest.mark.parametrize("name", ["polar", "polar_spectrum", "polar_rings8"])
def test_descriptor_is_heading_invariant(name: str) -> None:
    cfg = get_config(name)
    torch.manual_seed(0)
    net = build_network(cfg).eval()
    assert isinstance(net, PolarNetwork)
    p = _cloud(1)
    with torch.inference_mode():
        d = net(p)
        assert d.shape == (1, cfg.descriptor_dim)
        assert float(d.norm()) == pytest.approx(1.0, abs=1e-5)
        # 4 sectors (the pooling along sectors) of 64: exactly invariant, whatever the weights
        for k in (1, 3, 10):
            dk = net(_rotated(p, 2 * math.pi * 4 * k / cfg.polar.sectors))
            assert torch.allclose(d, dk, atol=1e-4), k
        other = net(_cloud(2))
        assert float((d * other).sum()) < float((d * net(_rotated(p, 2 * math.pi * 4 / 64))).sum())


def test_ring_pools_keep_rings_for_the_sector_pooling() -> None:
    every, two = PolarConfig(), PolarConfig(ring_pools=2)
    assert (every.out_rings, every.out_sectors, two.out_rings, two.out_sectors) == (4, 16, 8, 16)
    assert [two.pool_size(i) for i in (1, 2, 3)] == [(2, 1), (2, 2), (1, 2)]
    assert [every.pool_size(i) for i in (1, 2, 3)] == [(2, 1), (2, 2), (2, 2)]
    net = PolarNetwork(two, 64).eval()
    with torch.inference_mode():
        h = net.features(polar_occupancy(_cloud(3), two))
    assert h.shape == (1, 128, 8, 16) and net.head.in_features == 2 * 128 * 8
    for bad in (4, -1):
        with pytest.raises(ValueError, match="ring_pools"):
            PolarConfig(ring_pools=bad)
    with pytest.raises(ValueError, match="must divide by 4"):
        PolarConfig(rings=6, ring_pools=2)


def test_sector_pooling_values_and_order() -> None:
    from model.network.polar import pool_sectors

    torch.manual_seed(0)
    h = torch.rand(2, 3, 4, 8)
    mm = pool_sectors(h, "max_mean")  # the order the shipped weights' head was trained on
    assert torch.equal(mm, torch.cat([h.amax(dim=3), h.mean(dim=3)], dim=1).flatten(1))
    sp = pool_sectors(h, "spectrum").view(2, 6, 3, 4)  # max, then |X_f| / S for f = 0..4
    assert torch.equal(sp[:, 0], h.amax(dim=3))
    assert torch.allclose(sp[:, 1], h.mean(dim=3), atol=1e-6)
    tone = torch.cos(torch.arange(8) * 2 * math.pi * 3 / 8).expand(1, 1, 1, 8)  # frequency 3 alone
    assert torch.allclose(pool_sectors(tone, "spectrum")[0, 1:], torch.tensor([0, 0, 0, 0.5, 0]), atol=1e-6)
    assert torch.allclose(pool_sectors(torch.roll(h, 3, dims=3), "spectrum"), pool_sectors(h, "spectrum"), atol=1e-6)
    with pytest.raises(ValueError, match="sector_pooling"):
        PolarConfig(sector_pooling="median")


def test_oriented_descriptor_turns_with_the_heading() -> None:
    """``sector_pooling="none"`` keeps the sectors: a rotation by whole sectors of the last stage (22.5 degrees)
    permutes the head's input exactly, and the descriptor changes; rotated back by yaw TTA's step it is the same."""
    from model.network.polar import pool_sectors

    torch.manual_seed(0)
    h = torch.rand(2, 3, 4, 8)
    kept = pool_sectors(h, "none").view(2, 8, 3, 4)  # (B, S, C, R): sector-major
    assert torch.equal(kept, h.permute(0, 3, 1, 2))
    assert torch.equal(pool_sectors(torch.roll(h, 1, dims=3), "none").view(2, 8, 3, 4), torch.roll(kept, 1, dims=1))
    cfg = get_config("polar_oriented")
    net = build_network(cfg).eval()
    assert cfg.polar.pooled_per_ring == cfg.polar.out_sectors == 16 and net.head.in_features == 16 * 128 * 4
    p = _cloud(1)
    step = 2 * math.pi / cfg.polar.out_sectors
    with torch.inference_mode():
        d, turned = net(p), net(_rotated(p, step))
        assert float((d * turned).sum()) < 0.999
        occ = polar_occupancy(p, cfg.polar)
        assert torch.equal(polar_occupancy(_rotated(p, step), cfg.polar), torch.roll(occ, 4, dims=3))


def test_oriented_turns_from_one_pass_equal_the_shifted_occupancy() -> None:
    """:meth:`PolarNetwork.embed_turns`: rotation ``r`` of ``R`` from one pass (the last features shifted) equals the
    network on the occupancy shifted by ``r * sectors / R``, and on the cloud itself turned by ``2 pi r / R``
    (random points, none on a sector edge here); only shifts of whole last-stage sectors are offered."""
    from model.embed import Embedder

    cfg = get_config("polar_oriented")
    torch.manual_seed(0)
    net = build_network(cfg).eval()
    p = torch.cat([_cloud(2), _cloud(3)])
    with torch.inference_mode():
        occ = polar_occupancy(p, cfg.polar)
        for n_rot in (16, 4):
            turns = net.embed_turns(occ, n_rot)
            assert turns.shape == (2, n_rot, cfg.descriptor_dim)
            for r in range(n_rot):
                shifted = net.embed_occupancy(torch.roll(occ, r * cfg.polar.sectors // n_rot, dims=3))
                torch.testing.assert_close(turns[:, r], shifted, atol=1e-6, rtol=0)
        turned = net(_rotated(p, 2 * math.pi * 3 / 16))
        torch.testing.assert_close(net.embed_turns(occ, 16)[:, 3], turned, atol=1e-6, rtol=0)
        assert float((turns[0, 0] * turns[0, 1]).sum()) < 0.999
    emb = Embedder(net, cfg, "oriented", device="cpu")
    assert emb.turns_by_shift(16) and not emb.turns_by_shift(3)
    with torch.inference_mode():
        want = net.embed_turns(occ, 16).numpy()
    np.testing.assert_allclose(emb.embed_turns(p.numpy(), 16), want, atol=1e-6)
    assert [net.turns_by_shift(r) for r in (1, 2, 8, 16, 3, 32)] == [True, True, True, True, False, False]
    assert not build_network(get_config("polar")).turns_by_shift(16)  # invariant: nothing to turn
    with pytest.raises(ValueError, match="not a shift"):
        net.embed_turns(occ, 32)


@pytest.mark.parametrize("size", [(2, 1), (2, 2), (1, 2), (1, 1)])
def test_pair_max_pool_equals_max_pool2d(size: tuple[int, int]) -> None:
    """:class:`PairMaxPool` gives ``nn.MaxPool2d``'s values bitwise without gradients, ties (ReLU zeros) included,
    and its gradients with them (ties too); other factors are refused."""
    from model.network.polar import PairMaxPool

    torch.manual_seed(0)
    x = torch.relu(torch.randn(3, 5, 8, 16)).round(decimals=1)  # many ties, at zero and above
    with torch.inference_mode():
        assert torch.equal(PairMaxPool(size)(x), torch.nn.MaxPool2d(size)(x))
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    w = torch.randn_like(torch.nn.MaxPool2d(size)(x))
    (PairMaxPool(size)(a) * w).sum().backward()
    (torch.nn.MaxPool2d(size)(b) * w).sum().backward()
    assert torch.equal(a.grad, b.grad)
    with pytest.raises(ValueError, match="1 or 2"):
        PairMaxPool((3, 1))


def test_card_without_sector_pooling_loads_as_max_mean() -> None:
    d = get_config("polar").to_dict()
    del d["polar"]["sector_pooling"]  # cards written before the option existed
    assert NetworkConfig.from_dict(d).polar.sector_pooling == "max_mean"


def test_config_round_trip_and_grid_checks(tmp_path: Path) -> None:
    from model.embed import Embedder, save_model

    cfg = get_config("polar")
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    torch.manual_seed(0)
    net = build_network(cfg)
    save_model(net, cfg, tmp_path / "p.safetensors", {"metrics": {}})
    emb = Embedder.load(tmp_path / "p.safetensors", device="cpu")
    assert emb.config.polar == cfg.polar
    p = _cloud(3).numpy()
    with torch.inference_mode():
        want = net.eval()(torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(emb.embed(p), want, atol=1e-6)
    with pytest.raises(ValueError, match="must divide"):
        PolarConfig(rings=30)
    with pytest.raises(ValueError, match="increasing"):
        PolarConfig(heights_m=(3.0, 1.0))
    with pytest.raises(ValueError, match="no patch features"):
        net(torch.from_numpy(p), return_patches=True)


def test_shipped_polar_card() -> None:
    """The shipped polar (the default ensemble's first member, and a model of its own) loads by name, matches its
    card and carries what the service and the docs read."""
    from model.embed import Embedder
    from model.estimate import Calibration

    emb = Embedder.load("polar", device="cpu")
    card = emb.card
    assert emb.config.polar is not None and card["model_hash"] == emb.model_hash
    train = card["training"]["train_config"]
    assert train["network"] == "polar" and train["ssl"] is False and train["positive_radius_m"] == 20.0
    sets = {"va01_heldout", "va02_heldout", "ho_suburban_os128_heldout", "ho_industrial_livox_heldout",
            "ho_large_suburban_os128_heldout"}
    assert sets <= set(card["metrics"])
    # data plan 3: twenty-four training cities, and no city the card reports figures for among them
    trained = {name for name, c in card["training"]["cities"].items() if c["role"] == "train"}
    assert trained == {f"tr{i:02d}" for i in range(1, 25)}
    assert not trained & {card["metrics"][s]["eval_set"].split()[0] for s in sets}
    cal = Calibration.from_mapping(card["calibration"], "card")
    assert cal.max_density_ratio == card["calibration"]["max_density_ratio"]
    assert cal.pose.min_score == card["calibration"]["pose"]["min_score"]
    # ER's ks: chosen by the eval for each re-ranking, the ones the card's figures were measured at
    assert (cal.joint_er_k, cal.rerank) == (card["er_k"]["joint_k"], "none")
    assert {(card["metrics"][s]["k"], card["metrics"][s]["joint_k"]) for s in sets} == {(card["er_k"]["k"], cal.joint_er_k)}
    p = _cloud(5).numpy()
    p[..., :2] *= 0.7  # inside the unit square under any rotation
    yawed = _rotated(torch.from_numpy(p), 2 * math.pi * 12 / 64).numpy()
    np.testing.assert_allclose(emb.embed(p), emb.embed(yawed), atol=1e-4)
