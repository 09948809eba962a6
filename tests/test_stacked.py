"""Polar members run as one network of grouped convolutions (``model.network.stacked``) give each member's own
descriptors, and an ensemble uses them exactly where it should."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model.network.config import NetworkConfig, get_config
from model.network.ensemble import EnsembleNetwork
from model.network.model import build_network
from model.network.polar import PolarConfig, PolarNetwork, polar_occupancy
from model.network.stacked import STACK_BATCH, PolarStack

GRID = PolarConfig(rings=8, sectors=16, heights_m=(1.0, 5.0), channels=(4, 8, 8))


def _polar(seed: int, **grid: object) -> PolarNetwork:
    """A polar network with random weights and random BatchNorm statistics (so folding them is tested), eval mode."""
    torch.manual_seed(seed)
    net = PolarNetwork(dataclasses.replace(GRID, **grid), 12)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net.eval()


def _occupancy(b: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(b, 1024, 3, generator=g) * 2 - 1) * 0.7
    p[..., 2] = torch.rand(b, 1024, generator=g) * 0.4
    return polar_occupancy(p, GRID)


def test_a_stack_gives_each_members_descriptors() -> None:
    """Three members (two invariant, one that keeps its sectors) stacked: each member's plain descriptors and its
    turned ones (4 rotations) as the member alone gives them, to float rounding; the stack refuses members with
    other layers and members in training mode."""
    members = [_polar(0), _polar(1, sector_pooling="spectrum"), _polar(2, sector_pooling="none")]
    occ = _occupancy(3)
    stack = PolarStack(members)
    with torch.inference_mode():
        got = stack.embed(occ, [1, 1, 4])
        for m, part in zip(members[:2], got[:2], strict=True):
            torch.testing.assert_close(part, m.embed_occupancy(occ), atol=1e-6, rtol=0)
        torch.testing.assert_close(got[2], members[2].embed_turns(occ, 4), atol=1e-6, rtol=0)
        assert got[2].shape == (3, 4, 12)
    with pytest.raises(ValueError, match="same layers"):
        PolarStack([members[0], _polar(3, ring_pools=1)])
    with pytest.raises(ValueError, match="eval mode"):
        PolarStack([members[0], _polar(4).train()])


def _ensemble() -> EnsembleNetwork:
    member = dataclasses.replace(get_config("polar"), descriptor_dim=12, polar=GRID)
    cfg = NetworkConfig(name="ens", octree_depth=0, full_depth=0, stem_channels=(), stages=(), feature_depths=(),
                        descriptor_dim=8, members=(member, dataclasses.replace(member, name="b"),
                                                   dataclasses.replace(member, name="c", polar=dataclasses.replace(GRID, ring_pools=1))))
    torch.manual_seed(0)
    net = build_network(cfg)
    assert isinstance(net, EnsembleNetwork)
    with torch.no_grad():
        net.projection.copy_(torch.linalg.qr(torch.randn(36, 8))[0].T)
    return net.eval()


def test_an_ensemble_stacks_small_batches_without_gradients() -> None:
    """The two members with the same layers run as one stack at batches up to ``STACK_BATCH`` without gradients, and
    give what the members in turn give (with gradients, or a batch one larger); the stack follows the weights: after
    a member's weights change in place, the descriptors are the new weights'."""
    net = _ensemble()
    g = torch.Generator().manual_seed(1)
    pts = (torch.rand(STACK_BATCH + 1, 1024, 3, generator=g) * 2 - 1) * 0.7
    pts[..., 2] = pts[..., 2].abs() * 0.5
    with torch.enable_grad():
        one_by_one = net(pts).detach()
    assert not net._stacks
    with torch.inference_mode():
        torch.testing.assert_close(net(pts), one_by_one, atol=1e-6, rtol=0)
        assert not net._stacks  # STACK_BATCH + 1 submaps: member by member
        torch.testing.assert_close(net(pts[:STACK_BATCH]), one_by_one[:STACK_BATCH], atol=1e-6, rtol=0)
        assert list(net._stacks) == [(0, 1)]
    with torch.no_grad():
        net.members[1].features[0].conv.weight.mul_(-1)
    with torch.enable_grad():
        changed = net(pts[:2]).detach()
    assert not torch.allclose(changed, one_by_one[:2], atol=1e-3)
    with torch.inference_mode():
        torch.testing.assert_close(net(pts[:2]), changed, atol=1e-6, rtol=0)
    net.train()
    with torch.no_grad():
        net(pts[:2])
    net.eval()


def test_concurrent_first_calls_share_the_stacks() -> None:
    """The service embeds from several threads: first calls that race to build the stacks all get the members' own
    descriptors (each call keeps the cache it checked, whichever call replaces it)."""
    from concurrent.futures import ThreadPoolExecutor

    net = _ensemble()
    g = torch.Generator().manual_seed(3)
    pts = (torch.rand(2, 1024, 3, generator=g) * 2 - 1) * 0.7
    with torch.enable_grad():
        want = net(pts).detach()

    def embed(_: int) -> torch.Tensor:
        with torch.inference_mode():
            return net(pts)

    with ThreadPoolExecutor(4) as pool:
        for got in pool.map(embed, range(16)):
            torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    assert list(net._stacks) == [(0, 1)]


def test_the_shipped_default_stacked_equals_its_members_in_turn() -> None:
    """``polar_ensemble_oriented``, the default model (13 members: 11 with the same layers, 2 ``polar_rings8``) at batch 2, plain and
    under its 16 rotations: the stacks' descriptors are the members-in-turn ones to float rounding."""
    from model.embed import Embedder

    net = Embedder.load("polar_ensemble_oriented", device="cpu").model
    assert isinstance(net, EnsembleNetwork)
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(2, 4096, 3, generator=g) * 2 - 1
    pts[..., 2] = pts[..., 2].abs() * 0.3
    oriented = [m.cfg.sector_pooling == "none" for m in net.members]
    with torch.enable_grad():
        plain, turned = net(pts).detach(), net.embed_turns(pts, 16, oriented).detach()
    with torch.inference_mode():
        torch.testing.assert_close(net(pts), plain, atol=1e-6, rtol=0)
        torch.testing.assert_close(net.embed_turns(pts, 16, oriented), turned, atol=1e-6, rtol=0)
    assert sorted(len(k) for k in net._stacks) == [2, 11]
