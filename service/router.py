"""``agloc route``: one HTTP front for several serving nodes (a country split over machines, docs/capacity.md §4).

Each node is an ``agloc serve`` of a store or of a catalog of shards — one machine's share of the tiles. The
router holds no store, loads no model and parses no upload. At start (and while a node is unknown) it reads each
node's ``/readyz`` (model, tiles, and a catalog's shards with their WGS84 bboxes) and ``/coverage`` (a store's
bbox), and refuses nodes of different models. Then:

* ``POST /localize`` and ``POST /localize/batch``: with a prior (``prior_lat``, ``prior_lon``, ``prior_radius_m``)
  the request goes to the nodes whose shards' tile centres can lie in the prior circle (:func:`centre_box`
  against the circle's bounding box), without one to every node, concurrently, body and query as received. One node's answer is returned as it is; several are merged by
  :func:`merge_answers`.
* ``GET /tiles/{id}``: the nodes in turn until one knows the id; 404 from all is 404. ``GET /tiles?bbox``: the
  nodes' tiles one node after the other, paged over the whole (``numberMatched`` their sum). Items' links point
  at the router.
* ``GET /coverage``: the union of the nodes' coverage. ``/healthz``; ``/readyz``: 200 when every node is ready.

What merging gives. With ``rerank=none`` the merged matches are exactly one store's cosine top-k over all nodes
(each node's top-k holds every one of its tiles that can be in the global top-k). With ER each node re-ranks over
its own tiles, as a catalog with per-shard graphs does (the approximation measured in docs/capacity.md §4), and
the merge orders by those distances; ``initial_rank`` is the rank in the match's own node.

Errors: a node's 4xx (a bad scan or parameter: every node judges the same bytes) is passed on as it is; a node that
cannot be reached, times out or answers 5xx makes the answer 502 naming the node (the answer would miss its
tiles), one that is not ready (down since, or never up) 503 with ``Retry-After`` naming it; 503 from a node
(busy) is passed on with its ``Retry-After``. The router forwards at most ``max_inflight`` requests at once
(``AGLOC_ROUTER_MAX_INFLIGHT``, 32; their bodies are held in memory), lets as many wait, and answers more with 503. The ``X-API-Key`` header is forwarded: the
nodes check keys. Every answer carries ``X-Agloc-Nodes``, the nodes asked.
"""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any

import httpx
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.errors import error_response
from service.stac import GEOJSON

METRES_PER_DEGREE = 111_320.0
"""Length of a degree of latitude (and of longitude at the equator), metres: the prior circle's bounding box."""
PROBE_TIMEOUT_S = 5.0
"""Seconds a readiness probe of a node may take."""
PROBE_EVERY_S = 2.0
"""A node that is not ready is probed again at most this often (requests meanwhile answer 503 naming it)."""
VERIFIED_APART_M = 10.0
"""Two nodes' verified poses farther apart than this make the merged pose unverified (the place is ambiguous),
the distance at which a node's own registration looks for a second place (``peak_ratio``)."""


class RouterSettings(BaseSettings):
    """Settings of ``agloc route``; every field can come from ``AGLOC_ROUTER_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="AGLOC_ROUTER_", extra="ignore")

    nodes: Annotated[list[str], NoDecode] = Field(default_factory=list, description="node base URLs, comma-separated")
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    timeout_s: float = Field(120.0, gt=0, description="seconds to wait for a node's answer")
    max_upload_mb: float = Field(200.0, gt=0, description="request body limit in MB (10^6 bytes)")
    max_inflight: int = Field(32, ge=1, description="requests forwarded at once; more wait, up to as many again,"
                              " then 503 (bodies are held in memory while forwarded)")

    @field_validator("nodes", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        return [str(v).strip().rstrip("/") for v in value] if isinstance(value, list) else value


class NodeError(Exception):
    """A node that cannot answer (unreachable, timed out, 5xx: 502) or is not ready (503); the message names it."""

    def __init__(self, message: str, status: int = 502) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class Node:
    """One serving node: its URL and, once read, what it serves (``boxes``: WGS84 (west, south, east, north) of its
    shards, or of its store)."""

    url: str
    ready: bool = False
    reason: str = "not asked yet"
    probed: float = -math.inf
    """``time.monotonic()`` of the last readiness probe."""
    model_hash: str | None = None
    tiles: int = 0
    boxes: list[tuple[float, float, float, float]] = field(default_factory=list)

    def meets(self, box: tuple[float, float, float, float]) -> bool:
        w, s, e, n = box
        return any(b[0] <= e and b[2] >= w and b[1] <= n and b[3] >= s for b in self.boxes)

    def status(self) -> dict[str, Any]:
        return {"url": self.url, "ready": self.ready, "reason": None if self.ready else self.reason,
                "tiles": self.tiles, "model_hash": self.model_hash}


def prior_box(lat: float, lon: float, radius_m: float) -> tuple[float, float, float, float]:
    """The WGS84 bounding box (west, south, east, north; degrees) of the circle of ``radius_m`` metres around
    (lat, lon), widened by 1 % for the sphere's approximation."""
    dlat = 1.01 * radius_m / METRES_PER_DEGREE
    dlon = dlat / max(math.cos(math.radians(lat)), 1e-6)
    return lon - dlon, lat - dlat, lon + dlon, lat + dlat


def centre_box(footprints: tuple[float, float, float, float], half_m: float) -> tuple[float, float, float, float]:
    """A WGS84 box holding every tile centre of a footprint bbox (degrees): each side moved in by ``half_m`` (half a
    tile), converted to degrees where a metre spans the fewest (the longest degree of latitude, the box's latitude
    nearest the equator), so the box errs on the large side. Routing by it sends a prior to the nodes whose tile
    centres can lie inside the circle (a footprint bbox reaches half a tile past them, and tiles overlap)."""
    w, s, e, n = footprints
    dlat = half_m / 111_700.0
    widest = 0.0 if s <= 0.0 <= n else min(abs(s), abs(n))
    dlon = dlat / max(math.cos(math.radians(widest)), 1e-6)
    if e - w <= 2 * dlon or n - s <= 2 * dlat:
        return ((w + e) / 2, (s + n) / 2, (w + e) / 2, (s + n) / 2)
    return w + dlon, s + dlat, e - dlon, n - dlat


def _distance_m(a: dict[str, Any], b: dict[str, Any]) -> float:
    """Great-circle distance between two answers' ``lat``/``lon`` (metres, spherical Earth)."""
    p1, p2 = math.radians(a["lat"]), math.radians(b["lat"])
    dp, dl = p2 - p1, math.radians(b["lon"] - a["lon"])
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6_371_008.8 * math.asin(min(1.0, math.sqrt(h)))


def merge_answers(answers: list[dict[str, Any]], top_k: int) -> dict[str, Any]:
    """One ``/localize`` answer from several nodes' answers to the same scan (module docstring): the matches of all
    by ``distance`` (ties: node order, then rank), the first ``top_k``, ranks renumbered; the pose that is verified,
    then of the highest ``score``, made unverified when another node's verified pose lies more than
    :data:`VERIFIED_APART_M` away; the estimate (and ``pose_points``) of the node that gave the pose, else of the node
    of the first match; per-stage times the slowest node's."""
    ranked = sorted(((m["distance"], i, m["rank"], m) for i, a in enumerate(answers) for m in a["matches"]),
                    key=lambda t: t[:3])[:top_k]
    matches = [{**m, "rank": r + 1} for r, (_, _, _, m) in enumerate(ranked)]
    posed = [(i, a["pose"]) for i, a in enumerate(answers) if a.get("pose") is not None]
    source = ranked[0][1] if ranked else 0
    pose = None
    if posed:
        source, pose = max(posed, key=lambda t: (t[1]["verified"], t[1]["score"], -t[0]))
        rivals = [p for i, p in posed if i != source and p["verified"] and _distance_m(p, pose) > VERIFIED_APART_M]
        if pose["verified"] and rivals:
            pose = {**pose, "verified": False}
    chosen = answers[source]
    timing: dict[str, float] = {}
    for a in answers:
        for k, v in a["timing_ms"].items():
            timing[k] = max(timing.get(k, 0.0), float(v))
    out = {**chosen, "matches": matches, "pose": pose, "timing_ms": timing}
    return out


class Router:
    """The nodes and the HTTP client that asks them."""

    def __init__(self, settings: RouterSettings, client: httpx.AsyncClient) -> None:
        self.settings = settings
        self.client = client
        self.nodes = [Node(u) for u in settings.nodes]
        self.slots = asyncio.Semaphore(settings.max_inflight)
        self.waiting = 0
        """Requests waiting for a slot."""

    async def forward(self, request: Request, merge: Callable[[list[dict[str, Any]]], dict[str, Any]]) -> Response:
        """A request with an upload to its nodes (:meth:`targets`), answered as one (``merge`` of several nodes'
        JSON). At most ``max_inflight`` at once and as many waiting; more: 503."""
        cap = self.settings.max_inflight
        if self.waiting >= cap:
            return error_response(503, f"busy: {2 * cap} requests in the router (AGLOC_ROUTER_MAX_INFLIGHT)",
                                  {"Retry-After": "1"})
        self.waiting += 1
        try:
            await self.slots.acquire()
        finally:
            self.waiting -= 1
        try:
            return await self._forward(request, merge)
        finally:
            self.slots.release()

    async def _forward(self, request: Request, merge: Callable[[list[dict[str, Any]]], dict[str, Any]]) -> Response:
        body = await _body(request, self.settings.max_upload_mb)
        if isinstance(body, Response):
            return body
        t0 = time.perf_counter()
        nodes = await self.targets(request)
        answers = await self.ask(nodes, request, body)
        header = {"X-Agloc-Nodes": ",".join(n.url for n in nodes)}
        passed = _passed_on(nodes, answers)
        if passed is not None:
            passed.headers.update(header)
            return passed
        out = answers[0].json() if len(answers) == 1 else merge([r.json() for r in answers])
        _add_route_time(out, (time.perf_counter() - t0) * 1000.0)
        return JSONResponse(out, headers=header)

    async def refresh(self) -> None:
        """Probe the nodes not ready (``/readyz``, ``/coverage``; each at most every :data:`PROBE_EVERY_S` s, within
        :data:`PROBE_TIMEOUT_S` s, so a node that is down does not hold every request); then check that all serve
        one model."""
        now = time.monotonic()
        due = [n for n in self.nodes if not n.ready and now - n.probed >= PROBE_EVERY_S]
        for n in due:
            n.probed = now
        await asyncio.gather(*(self._read(n) for n in due))
        models = {n.model_hash for n in self.nodes if n.ready}
        if len(models) > 1:
            for n in self.nodes:
                n.ready, n.reason = False, f"the nodes serve {len(models)} different models; route one model"

    async def _read(self, node: Node) -> None:
        try:
            r = await self.client.get(f"{node.url}/readyz", timeout=PROBE_TIMEOUT_S)
            if r.status_code != 200:
                node.reason = f"/readyz answered {r.status_code}: {_detail(r)}"
                return
            ready = r.json()
            c = await self.client.get(f"{node.url}/coverage", timeout=PROBE_TIMEOUT_S)
            c.raise_for_status()
            cov = c.json()
            footprints = [s["bbox"] for s in ready.get("shards") or []] or [cov["bbox"]]
            half = float(cov["properties"]["tile_size_m"]) / 2
            boxes = [centre_box(tuple(float(v) for v in b), half) for b in footprints]  # type: ignore[arg-type]
        except (httpx.HTTPError, ValueError, KeyError, TypeError) as exc:
            node.reason = f"cannot read it ({type(exc).__name__}: {exc})"
            return
        node.model_hash, node.tiles, node.boxes = str(ready.get("model_hash")), int(ready.get("tiles", 0)), boxes
        node.ready, node.reason = True, ""

    async def targets(self, request: Request) -> list[Node]:
        """The nodes a request goes to (module docstring); :class:`NodeError` while any of them is not ready."""
        await self.refresh()
        q = request.query_params
        nodes = self.nodes
        if all(q.get(k) for k in ("prior_lat", "prior_lon", "prior_radius_m")):
            try:
                box = prior_box(float(q["prior_lat"]), float(q["prior_lon"]), float(q["prior_radius_m"]))
                nodes = [n for n in self.nodes if n.meets(box) or not n.boxes]  # unknown coverage: asked
            except ValueError:
                pass  # a malformed prior: every node answers 422 on it
        missing = [n for n in nodes if not n.ready]
        if missing:
            raise NodeError("; ".join(f"node {n.url} is not ready: {n.reason}" for n in missing), 503)
        return nodes

    async def ask(self, nodes: list[Node], request: Request, body: bytes) -> list[httpx.Response]:
        """Forward ``request`` (method, path, query, body, content type, API key) to ``nodes`` concurrently."""
        headers = {k: v for k, v in request.headers.items() if k.lower() in ("content-type", "x-api-key")}

        async def one(node: Node) -> httpx.Response:
            try:
                return await self.client.request(request.method, f"{node.url}{request.url.path}",
                                                 params=request.query_params, content=body, headers=headers)
            except httpx.HTTPError as exc:
                node.ready, node.reason = False, f"{type(exc).__name__}: {exc}"
                raise NodeError(f"node {node.url} did not answer ({type(exc).__name__}: {exc})") from exc

        return list(await asyncio.gather(*(one(n) for n in nodes)))


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail"))
    except ValueError:
        return r.text[:200]


def _passed_on(nodes: list[Node], answers: list[httpx.Response]) -> Response | None:
    """The answer to give as it is, when a node did not answer 200: its 4xx or 503, else 502 for a 5xx."""
    for node, r in zip(nodes, answers, strict=True):
        if r.status_code == 200:
            continue
        if r.status_code < 500 or r.status_code == 503:
            keep = {k: v for k, v in r.headers.items() if k.lower() in ("retry-after", "content-type")}
            return Response(r.content, status_code=r.status_code, headers=keep)
        raise NodeError(f"node {node.url} answered {r.status_code}: {_detail(r)}")
    return None


routes = APIRouter()


def _router(request: Request) -> Router:
    return request.app.state.router


@routes.post("/localize")
async def localize(request: Request) -> Response:
    """``/localize`` of the nodes the prior meets (all without one), merged."""
    return await _router(request).forward(request, lambda a: merge_answers(a, _top_k(request)))


@routes.post("/localize/batch")
async def localize_batch(request: Request) -> Response:
    """``/localize/batch`` of the same nodes, merged scan by scan."""
    def merge(answers: list[dict[str, Any]]) -> dict[str, Any]:
        per_scan = zip(*(a["results"] for a in answers), strict=True)
        return {"results": [merge_answers(list(s), _top_k(request)) for s in per_scan],
                "timing_ms": {k: max(float(a["timing_ms"].get(k, 0.0)) for a in answers)
                              for k in answers[0]["timing_ms"]}}
    return await _router(request).forward(request, merge)


@routes.get("/tiles/{tile_id}")
async def tile(request: Request, tile_id: str) -> Response:
    """The first node that knows the tile (404 when none does); its links point at the router."""
    router = _router(request)
    for node in await router.targets(request):
        r = (await router.ask([node], request, b""))[0]
        if r.status_code != 404:
            passed = _passed_on([node], [r])
            if passed is not None:
                return passed
            return JSONResponse(_relinked(r.json(), node.url, str(request.base_url)), media_type=GEOJSON)
    return error_response(404, f"no tile {tile_id!r} on any node")


@routes.get("/tiles")
async def tiles(request: Request) -> Response:
    """The nodes' tiles in a bbox as one paged FeatureCollection: node after node, in the router's node order
    (each node's own order within), ``numberMatched`` their sum, ``limit``/``offset`` over the whole."""
    router = _router(request)
    try:
        limit = int(request.query_params.get("limit", 100))
        offset = int(request.query_params.get("offset", 0))
    except ValueError:
        return error_response(422, "limit and offset must be integers")
    if not (1 <= limit <= 1000 and 0 <= offset <= 10_000_000):
        return error_response(422, "limit must be in 1..1000 and offset in 0..10000000")
    page = await _tiles_page(router, await router.targets(request), request, limit, offset)
    return page if isinstance(page, Response) else JSONResponse(page, media_type=GEOJSON)


@routes.get("/coverage")
async def coverage(request: Request) -> Response:
    """The nodes' coverage features as one FeatureCollection."""
    router = _router(request)
    nodes = await router.targets(request)
    answers = await router.ask(nodes, request, b"")
    passed = _passed_on(nodes, answers)
    if passed is not None:
        return passed
    return JSONResponse({"type": "FeatureCollection", "features": [r.json() for r in answers]}, media_type=GEOJSON)


@routes.get("/healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@routes.get("/readyz")
async def readyz(request: Request) -> JSONResponse:
    """200 when every node is ready (and all serve one model), else 503; each node's state."""
    router = _router(request)
    await router.refresh()
    ok = bool(router.nodes) and all(n.ready for n in router.nodes)
    body = {"status": "ready" if ok else "not ready", "tiles": sum(n.tiles for n in router.nodes),
            "nodes": [n.status() for n in router.nodes]}
    return JSONResponse(body, status_code=200 if ok else 503)


def create_router(settings: RouterSettings | None = None) -> FastAPI:
    """The router app over ``settings.nodes``."""
    settings = settings or RouterSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async with httpx.AsyncClient(timeout=settings.timeout_s) as client:
            app.state.router = Router(settings, client)
            await app.state.router.refresh()
            yield

    app = FastAPI(title="agloc router", description=__doc__, lifespan=lifespan)

    @app.exception_handler(NodeError)
    async def _node_error(_: Request, exc: NodeError) -> JSONResponse:
        return error_response(exc.status, str(exc), {"Retry-After": "5"} if exc.status == 503 else None)

    app.include_router(routes)
    return app


async def _body(request: Request, max_upload_mb: float) -> bytes | Response:
    """The request body, or a 413 answer past ``max_upload_mb`` (counted as it arrives)."""
    limit, chunks, size = int(max_upload_mb * 1e6), [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            return error_response(413, f"upload larger than {max_upload_mb:g} MB (AGLOC_ROUTER_MAX_UPLOAD_MB)")
        chunks.append(chunk)
    return b"".join(chunks)


async def _tiles_page(router: Router, nodes: list[Node], request: Request, limit: int, offset: int
                      ) -> dict[str, Any] | Response:
    """``/tiles`` over ``nodes``: each node's count (a one-tile page), then the pages that cover
    ``[offset, offset + limit)``, links pointing at the router."""
    bbox = request.query_params.get("bbox")
    base = str(request.base_url).rstrip("/")

    async def page(node: Node, n: int, skip: int) -> httpx.Response:
        params = {"limit": n, "offset": skip, **({"bbox": bbox} if bbox else {})}
        headers = {k: v for k, v in request.headers.items() if k.lower() == "x-api-key"}
        try:
            return await router.client.get(f"{node.url}/tiles", params=params, headers=headers)
        except httpx.HTTPError as exc:
            raise NodeError(f"node {node.url} did not answer ({type(exc).__name__}: {exc})") from exc

    firsts = list(await asyncio.gather(*(page(n, 1, 0) for n in nodes)))
    passed = _passed_on(nodes, firsts)
    if passed is not None:
        return passed
    counts = [int(r.json()["numberMatched"]) for r in firsts]
    feats: list[dict[str, Any]] = []
    skip = offset
    for node, n in zip(nodes, counts, strict=True):
        if len(feats) < limit and skip < n:
            r = await page(node, limit - len(feats), skip)
            passed = _passed_on([node], [r])
            if passed is not None:
                return passed
            feats += [_relinked(f, node.url, base) for f in r.json()["features"]]
        skip = max(0, skip - n)
    total = sum(counts)
    query = f"{'bbox=' + bbox + '&' if bbox else ''}limit={limit}"
    links = [{"rel": "self", "href": f"{base}/tiles?{query}&offset={offset}", "type": GEOJSON}]
    if offset + len(feats) < total:
        links.append({"rel": "next", "href": f"{base}/tiles?{query}&offset={offset + limit}", "type": GEOJSON})
    return {"type": "FeatureCollection", "features": feats, "numberMatched": total, "numberReturned": len(feats),
            "links": links}


def _relinked(item: dict[str, Any], node_url: str, base: str) -> dict[str, Any]:
    """A node's STAC item with its links pointing at the router (``base``) instead of the node."""
    root = base.rstrip("/")
    links = [{**ln, "href": root + ln["href"][len(node_url):]} if str(ln.get("href", "")).startswith(node_url)
             else ln for ln in item.get("links") or []]
    return {**item, "links": links}


def _top_k(request: Request) -> int:
    m = re.fullmatch(r"\d{1,3}", request.query_params.get("top_k", "10"))
    return int(m.group(0)) if m else 10


def _add_route_time(out: dict[str, Any], ms: float) -> None:
    """``timing_ms["route"]``: the router's whole time for the request (forwarding and merging included)."""
    for r in out.get("results", [out]):
        r.setdefault("timing_ms", {})["route"] = round(ms, 3)
