"""The Embedder: a trained retrieval network (safetensors weights + JSON model card) that maps
preprocessed submaps ``(B, 4096, 3)`` float32 in ``[-1, 1]`` to ``(B, 256)`` L2-normalised descriptors.

Weights load with safetensors only (no pickle). ``model_hash`` is the sha256 of the weights file; a
store records it and :meth:`Embedder.check_compatible` refuses a store built by another model.
A shipped model ``NAME`` lives at ``model/weights/NAME.safetensors`` with its card ``NAME.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from model.files import sha256_file
from model.handcrafted import HandcraftedEmbedder, validate_points
from model.network.config import NetworkConfig, count_parameters
from model.network.ensemble import EnsembleNetwork
from model.network.model import RetrievalModel, build_network
from model.network.polar import PolarConfig, PolarNetwork, polar_occupancy

WEIGHTS_DIR: Path = Path(__file__).resolve().parent / "weights"
"""Where shipped models live (``<name>.safetensors`` + ``<name>.json``)."""

CARD_FORMAT = "agloc-retrieval-v1"

DESIGN_CHOICES: dict[str, str] = {
    "octree": "ocnn Octree of the (B, N, 3) points in [-1, 1], one batched octree (batch in key bits 48+)",
    "input_features": "per leaf node: mean point in [-1, 1] (3) + its offset from the voxel centre (3) (OctFormer 'P')",
    "stem": "OctFormer patch embedding: conv3 (paper) or linear (small) at the input depth, then kernel-2 stride-2 "
    "convs (each followed by a conv3 in paper, not in small) down to the first stage depth; BN + ReLU",
    "windows": "z-order windows of K nodes per cloud (each cloud padded to a multiple of K*D, so windows never mix "
    "clouds); dilation alternates D=1 / D=stage.dilation over blocks (OctFormer)",
    "attention": "pre-LN block: x += CPE(x) (depthwise 3x3x3 octree conv + BN); x += MHSA(LN x) with relative "
    "position bias (per-axis tables, offsets clamped at int(0.8*K*D^(1/3))); x += MLP(LN x)",
    "downsample": "kernel-2 stride-2 octree conv + BN between stages (OctFormer)",
    "aggregator": "per depth 4,3,2: Linear+LN to d, k learnable queries single-head cross-attention (keys=values), "
    "token fuser of residual 2-layer MLPs, one MLP-Mixer layer, flatten, L2-normalise (SALSA); the three vectors "
    "are concatenated, linearly projected to 256 and L2-normalised",
    "ssl": "26-neighbourhood in the octree; top-k (4) cosine-similar neighbours by teacher features; class-attention "
    "aggregation (anchor query) in student and teacher (teacher = EMA); DINO head (MLP, L2, cosine prototypes); "
    "teacher centering (momentum 0.9); symmetric term trains the student aggregation module (SelfPatch)",
    "ssl_schedule": "teacher = EMA of student (m 0.996) after warm-up (20 of 300 epochs); during warm-up the "
    "teacher is a copy of the student (m = 0); teacher in eval mode, BN statistics copied",
    "loss": "batch-hard triplet on squared L2 of L2-normalised descriptors, margin 0.3 (per query: farthest "
    "positive, nearest negative in the batch); total = L_global + 0.1 * L_SSL, where agloc's training adds "
    "a symmetric in-batch InfoNCE term (weight 1.0, temperature 0.1) to L_global: with the triplet alone "
    "both the SSL and the no-SSL runs collapsed to one point (runs logged in the issue note)",
    "optimiser": "AdamW lr 5e-4 (paper), weight decay 1e-4; 8 ground queries + 8 aerial positives per step",
    "regularisation": "stochastic depth per cloud (paper config 0.1, small 0); BatchNorm in convs/CPE, LayerNorm "
    "in attention/aggregator",
}

POLAR_DESIGN_CHOICES: dict[str, str] = {
    "input": "polar occupancy of the (B, N, 3) points in [-1, 1]: rings x sectors cells of the unit disc (50 m), "
    "one channel per height threshold above the submap's ground (model.network.polar)",
    "features": "3x3 convolutions, circular along the sectors and zero-padded along the rings, BN + ReLU; "
    "max-pooling halves the rings between stages and, from the second pooling on, the sectors",
    "invariance": "per ring and channel, the max over the sectors and their mean (sector_pooling max_mean) or the "
    "magnitudes of their Fourier transform (spectrum): a rotation by a multiple of the sector pooling leaves the "
    "descriptor unchanged, other rotations about so",
    "head": "linear to 256, L2-normalised",
    "loss": "batch-hard triplet (margin 0.3) + symmetric in-batch InfoNCE; no patch-level SSL (no patch features)",
    "optimiser": "AdamW, weight decay 1e-4, linear warm-up then cosine decay",
}
"""The ``design`` entry of a polar network's card (:data:`DESIGN_CHOICES` is the OctFormer network's)."""

ENSEMBLE_DESIGN_CHOICES: dict[str, str] = {
    "members": "trained networks (card: members), each embedding the submap; their L2-normalised descriptors "
    "concatenated and divided by sqrt(n), so that the inner product is the mean of the members' cosines",
    "projection": "a fixed linear map to 256 with orthonormal rows: the leading principal directions of the "
    "concatenated descriptors of training submaps (card: ensemble), then L2-normalised (model.network.ensemble)",
    "training": "none as a whole: each member trained alone (its run's config, seed and time in the card's members)",
}
"""The ``design`` entry of an ensemble's card."""


def _canonical_header(path: Path) -> None:
    """Rewrite a ``.safetensors`` file's JSON header with sorted keys, so that the same tensors and
    metadata always give the same bytes (and model hash): the writer orders the metadata keys at random.
    The header is the file's first ``8 + n`` bytes (``n`` little-endian u64, then JSON padded with spaces
    to a multiple of 8); tensor offsets are relative to the data after it, so they do not change."""
    import struct

    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    tmp = path.with_suffix(".safetensors.tmp")
    tmp.write_bytes(struct.pack("<Q", len(text)) + text + raw[8 + n :])
    os.replace(tmp, path)


def save_model(model: RetrievalModel | PolarNetwork | EnsembleNetwork, config: NetworkConfig, path: str | Path,
               card: dict[str, Any] | None = None) -> str:
    """Write ``path`` (``.safetensors``) and its JSON model card beside it; returns the model hash.

    The card holds ``card`` plus: name, format, config, model_hash, parameters, descriptor_dim, design.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        path = path.with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata={"format": CARD_FORMAT, "config": config.to_json()})
    _canonical_header(path)
    digest = sha256_file(path)
    full = dict(card or {})
    full.update(
        {
            "name": full.get("name", path.stem),
            "format": CARD_FORMAT,
            "config": config.to_dict(),
            "model_hash": digest,
            "weights_file": path.name,
            "parameters": count_parameters(model),
            "descriptor_dim": config.descriptor_dim,
        }
    )
    full.setdefault("design", ENSEMBLE_DESIGN_CHOICES if config.members else
                    POLAR_DESIGN_CHOICES if config.polar is not None else DESIGN_CHOICES)
    path.with_suffix(".json").write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
    return digest


def resolve_weights(name_or_path: str | Path) -> Path:
    """A shipped model name -> ``model/weights/<name>.safetensors``; a path is used as given."""
    p = Path(name_or_path)
    if p.suffix == ".safetensors" or p.is_file() or p.parent != Path("."):
        return p
    return WEIGHTS_DIR / f"{p}.safetensors"


def default_device() -> torch.device:
    """CUDA when available, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class Embedder:
    """Wraps a :class:`RetrievalModel`, a :class:`PolarNetwork` or an :class:`EnsembleNetwork` for inference:
    ``embed(points) -> (B, 256)`` float32."""

    def __init__(
        self,
        model: RetrievalModel | PolarNetwork | EnsembleNetwork,
        config: NetworkConfig,
        name: str,
        model_hash: str | None = None,
        card: dict[str, Any] | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        self.device = torch.device(device) if device is not None else default_device()
        self.model = model.to(self.device).eval()
        self.config = config
        self.name = name
        self.card = card or {}
        if model_hash is None:  # hash of the in-memory weights as they would be saved
            h = hashlib.sha256()
            for k, v in sorted(model.state_dict().items()):
                h.update(k.encode())
                h.update(v.detach().cpu().contiguous().numpy().tobytes())
            model_hash = h.hexdigest()
        self.model_hash = model_hash

    @classmethod
    def load(cls, name_or_path: str | Path, device: str | torch.device | None = None) -> Embedder:
        """Load ``<name>.safetensors`` + ``<name>.json`` (a shipped name or a path); safetensors only."""
        path = resolve_weights(name_or_path)
        card_path = path.with_suffix(".json")
        if not path.is_file():
            raise FileNotFoundError(f"no model weights at {path}")
        if not card_path.is_file():
            raise FileNotFoundError(f"no model card {card_path} beside {path.name}")
        card = json.loads(card_path.read_text())
        if card.get("format") != CARD_FORMAT:
            raise ValueError(f"{card_path}: not an agloc retrieval model card (format {card.get('format')!r})")
        digest = sha256_file(path)
        if card.get("model_hash") not in (None, digest):
            raise ValueError(f"{path}: weights hash {digest[:12]} does not match its card ({card['model_hash'][:12]})")
        config = NetworkConfig.from_dict(card["config"])
        model = build_network(config)
        model.load_state_dict(load_file(str(path), device="cpu"), strict=True)
        return cls(model, config, card.get("name", path.stem), digest, card, device)

    @property
    def descriptor_dim(self) -> int:
        """Descriptor size (256)."""
        return self.config.descriptor_dim

    @property
    def dim(self) -> int:
        """Alias of :attr:`descriptor_dim`."""
        return self.config.descriptor_dim

    def check_compatible(self, store_model_hash: str) -> None:
        """Raise ``ValueError`` when a store was built by a different model."""
        if store_model_hash != self.model_hash:
            raise ValueError(
                f"store was built by model {store_model_hash[:12]}, this embedder is {self.name} "
                f"({self.model_hash[:12]}); rebuild the store or load the matching model"
            )

    def embed(self, points: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """``(B, N, 3)`` float32 in ``[-1, 1]`` -> ``(B, descriptor_dim)`` float32, L2-normalised rows."""
        return self._in_batches(validate_points(points), batch_size, (self.config.descriptor_dim,), self.model)

    def _in_batches(self, pts: np.ndarray, step: int, shape: tuple[int, ...],
                    fn: Callable[[torch.Tensor], torch.Tensor]) -> np.ndarray:
        """``fn`` over the clouds of ``pts`` (validated, float32), ``step`` at a time on the device without gradients,
        into a ``(len(pts), *shape)`` float32 array."""
        out = np.empty((len(pts), *shape), np.float32)
        with torch.inference_mode():
            for i in range(0, len(pts), step):
                out[i : i + step] = fn(torch.from_numpy(pts[i : i + step]).to(self.device)).float().cpu().numpy()
        return out

    @property
    def grid(self) -> tuple[int, int, tuple[float, ...]] | None:
        """``(rings, sectors, heights_m)`` of the polar occupancy the network reads (a polar network, or an
        ensemble of polar members on one grid), else None: what :meth:`occupancy` and :meth:`embed_occupancy` need."""
        if isinstance(self.model, EnsembleNetwork):
            return self.model.grid
        return self.model.cfg.grid if isinstance(self.model, PolarNetwork) else None

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        """``(B, N, 3)`` float32 in ``[-1, 1]`` -> ``(B, C, rings, sectors)`` bool: the polar occupancy of each cloud on
        :attr:`grid` (:func:`model.network.polar.polar_occupancy`)."""
        grid = self.grid
        if grid is None:
            raise ValueError(f"{self.name} reads no polar occupancy")
        rings, sectors, heights = grid
        cfg = PolarConfig(rings=rings, sectors=sectors, heights_m=heights)
        return polar_occupancy(torch.from_numpy(validate_points(points)), cfg).numpy().astype(bool)

    def embed_occupancy(self, occupancy: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """``(B, C, rings, sectors)`` bool occupancy on :attr:`grid` -> ``(B, descriptor_dim)`` float32, L2-normalised:
        :meth:`embed` of clouds with that occupancy (of a tile with some sectors emptied, ``model.visibility``)."""
        if self.grid is None:
            raise ValueError(f"{self.name} reads no polar occupancy")
        occ = np.ascontiguousarray(occupancy, dtype=np.float32)
        if occ.ndim != 4 or occ.shape[2:] != self.grid[:2] or occ.shape[1] != len(self.grid[2]):
            raise ValueError(f"occupancy of shape {occ.shape} is not on the grid {self.grid}")
        return self._in_batches(occ, batch_size, (self.config.descriptor_dim,), self.model.embed_occupancy)

    @property
    def query_rotations(self) -> int:
        """Test-time rotations a query at an unknown heading needs (:attr:`NetworkConfig.query_rotations`)."""
        return self.config.query_rotations

    def _oriented(self) -> list[bool]:
        """Per ensemble member: whether it needs test-time rotations (it keeps its sectors)."""
        return [m.query_rotations > 1 for m in self.config.members]

    def turns_by_shift(self, n_rot: int) -> bool:
        """Whether :meth:`embed_turns` can give ``n_rot`` rotations: a polar network that keeps its sectors, or an
        ensemble whose such members all do, with ``out_sectors`` a multiple of ``n_rot``."""
        if isinstance(self.model, EnsembleNetwork):
            oriented = self._oriented()
            return any(oriented) and self.model.turns_by_shift(n_rot, oriented)
        return isinstance(self.model, PolarNetwork) and self.model.turns_by_shift(n_rot)

    def embed_turns(self, points: np.ndarray, n_rot: int, batch_size: int = 32) -> np.ndarray:
        """``(B, N, 3)`` float32 in ``[-1, 1]`` -> ``(B, n_rot, descriptor_dim)``: each cloud turned by ``2 pi r /
        n_rot`` from one pass (:meth:`PolarNetwork.embed_turns`; needs :meth:`turns_by_shift`); what
        :meth:`embed_copies` of ``model.pipeline.yaw_copies`` gives but for points on a sector edge."""
        model, oriented = self.model, self._oriented()

        def turns(x: torch.Tensor) -> torch.Tensor:
            if isinstance(model, EnsembleNetwork):
                return model.embed_turns(x, n_rot, oriented)
            return model.embed_turns(polar_occupancy(x, model.cfg), n_rot)

        return self._in_batches(validate_points(points), batch_size, (n_rot, self.config.descriptor_dim), turns)

    def embed_copies(self, copies: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """``(B, R, N, 3)`` rotated copies of each cloud (copy 0 the cloud itself, ``model.pipeline.yaw_copies``)
        -> ``(B, R, descriptor_dim)``. An ensemble of invariant and oriented members embeds copy 0 alone with the
        invariant ones (:meth:`EnsembleNetwork.embed_copies`); any other network embeds every copy."""
        b, r = copies.shape[:2]
        oriented = self._oriented()
        if not isinstance(self.model, EnsembleNetwork) or all(oriented) or not any(oriented):
            return self.embed(copies.reshape(b * r, *copies.shape[2:]), batch_size).reshape(b, r, -1)
        pts = validate_points(copies.reshape(b * r, *copies.shape[2:])).reshape(copies.shape)
        model = self.model
        return self._in_batches(pts, max(1, batch_size // r), (r, self.config.descriptor_dim),
                                lambda x: model.embed_copies(x, oriented))


def load_any(name_or_path: str | Path, device: str | torch.device | None = None) -> Embedder | HandcraftedEmbedder:
    """``"scancontext"`` -> the hand-crafted baseline; anything else -> :meth:`Embedder.load`."""
    if str(name_or_path) == "scancontext":
        return HandcraftedEmbedder()
    return Embedder.load(name_or_path, device)
