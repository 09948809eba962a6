"""The fast octree ops in model.network.ops agree with ocnn 2.2.1 (same weights, same neighbours)."""

from __future__ import annotations

import ocnn
import pytest
import torch

from model.network.octree_input import OctreeBatch, build_octree, synthetic_submaps
from model.network.ops import (
    nempty_neighbours,
    octree_conv,
    octree_downsample,
    octree_dwconv,
    octree_upsample_index,
    to_padded_index,
)


@pytest.fixture(scope="module")
def octree() -> ocnn.octree.Octree:
    pts = torch.from_numpy(synthetic_submaps(2, 1024, seed=3))
    oc = build_octree(pts, depth=5, full_depth=2)
    oc.construct_all_neigh()
    return oc


@pytest.mark.parametrize("method", ["dense", "search"])
def test_neighbours_match_ocnn(octree: ocnn.octree.Octree, method: str) -> None:
    for d in range(1, 6):
        ref = octree.get_neigh(d, "333", 1, nempty=True)
        assert torch.equal(nempty_neighbours(octree, d, method), ref), d


def test_conv_matches_ocnn(octree: ocnn.octree.Octree) -> None:
    torch.manual_seed(0)
    d, cin, cout = 5, 5, 7
    n = int(octree.nnum_nempty[d])
    conv = ocnn.nn.OctreeConv(cin, cout, [3], stride=1, nempty=True)
    x = torch.randn(n, cin, requires_grad=True)
    ref = conv(x, octree, d)
    neigh = to_padded_index(nempty_neighbours(octree, d), n)
    ours = octree_conv(x, neigh, conv.weights)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", ["gather", "loop"])
def test_dwconv_matches_ocnn_forward_and_backward(octree: ocnn.octree.Octree, method: str) -> None:
    torch.manual_seed(0)
    d, c = 4, 6
    n = int(octree.nnum_nempty[d])
    dw = ocnn.nn.OctreeDWConv(c, [3], stride=1, nempty=True)
    x1 = torch.randn(n, c, requires_grad=True)
    x2 = x1.detach().clone().requires_grad_(True)
    w2 = dw.weights.detach().clone().squeeze(1).requires_grad_(True)  # (27, 1, C) -> (27, C)
    ref = dw(x1, octree, d)
    ours = octree_dwconv(x2, to_padded_index(nempty_neighbours(octree, d), n), w2, method=method)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(ref)
    ref.backward(g)
    ours.backward(g)
    torch.testing.assert_close(x2.grad, x1.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(w2.grad, dw.weights.grad.squeeze(1), rtol=1e-4, atol=1e-4)


def test_downsample_matches_ocnn_stride2(octree: ocnn.octree.Octree) -> None:
    torch.manual_seed(0)
    d, cin, cout = 5, 4, 3
    n = int(octree.nnum_nempty[d])
    conv = ocnn.nn.OctreeConv(cin, cout, [2], stride=2, nempty=True)
    x = torch.randn(n, cin)
    ref = conv(x, octree, d)
    ob = OctreeBatch(octree)
    ours = octree_downsample(x, ob.children_padded(d), conv.weights)
    assert ours.shape == (int(octree.nnum_nempty[d - 1]), cout)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


def test_upsample_index_is_parent(octree: ocnn.octree.Octree) -> None:
    d = 4
    parent = octree_upsample_index(octree, d)
    key_child = octree.key(d, nempty=True)
    key_parent = octree.key(d - 1, nempty=True)
    strip = (1 << 48) - 1
    assert torch.equal((key_child & strip) >> 3, key_parent[parent] & strip)
    assert torch.equal(key_child >> 48, key_parent[parent] >> 48)
