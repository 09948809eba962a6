"""``agloc serve``, ``agloc localize`` and ``agloc openapi``: ``configure_*(parser)`` adds arguments
(imports nothing heavy), ``run_*(args) -> int`` does the work. Wired into :mod:`service.cli`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_URL = "http://127.0.0.1:8000"  # of `agloc localize` when neither --url nor AGLOC_URL is given


class _WorkersRenamed(argparse.Action):
    """``agloc serve --workers``: renamed ``--threads`` (it set threads; ``--workers`` means processes elsewhere)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        parser.error("--workers is now --threads (the CPU worker threads of the service; AGLOC_WORKERS is unchanged)")


# -- agloc serve ----------------------------------------------------------------------------------------
def configure_serve(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc serve STORE|CATALOG``; unset ones fall back to ``AGLOC_*`` env vars, then defaults."""
    parser.add_argument("store", nargs="?", metavar="STORE|CATALOG",
                        help="store directory written by `agloc index`, or a catalog of shard stores written by"
                             " `agloc catalog build`/`split`, or the object-store URL of either (s3://...; pulled into"
                             " AGLOC_CACHE_DIR first) (or AGLOC_STORE)")
    parser.add_argument("--host", help="bind address (default 127.0.0.1, AGLOC_HOST)")
    parser.add_argument("--port", type=int, help="port (default 8000, AGLOC_PORT)")
    parser.add_argument("--threads", dest="workers", type=int, metavar="N", help="CPU worker threads (default 2, AGLOC_WORKERS)")
    parser.add_argument("--workers", action=_WorkersRenamed, help=argparse.SUPPRESS)
    parser.add_argument("--queue", type=int, help="jobs waiting before 503 (default 8, AGLOC_QUEUE)")
    parser.add_argument("--max-upload-mb", type=float, help="upload limit in MB (default 200, AGLOC_MAX_UPLOAD_MB)")
    parser.add_argument("--model", help="model name or path (default: the one the store's manifest names)")
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])


def run_serve(args: argparse.Namespace) -> int:
    """Load the store (or catalog) and its model first (exit 1 with the reason if that fails), then serve with
    uvicorn."""
    import uvicorn
    from pydantic import ValidationError

    from service.app import ResourceError, create_app, load_resources
    from service.settings import ServiceSettings

    overrides = {
        "store": args.store, "host": args.host, "port": args.port, "workers": args.workers, "queue": args.queue,
        "max_upload_mb": args.max_upload_mb, "model": args.model,
    }
    try:
        settings = ServiceSettings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        print(f"agloc serve: error: invalid settings: {exc}", file=sys.stderr)
        return 2
    try:
        resources = load_resources(settings)
    except ResourceError as exc:
        print(f"agloc serve: error: {exc}", file=sys.stderr)
        return 1
    app = create_app(settings, resources=resources)
    print(f"agloc serve: {resources.store!r} on http://{settings.host}:{settings.port}", file=sys.stderr)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level, workers=1)
    resources.close()
    return 0


# -- agloc route ----------------------------------------------------------------------------------------
def configure_route(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc route NODE_URL...``; unset ones fall back to ``AGLOC_ROUTER_*`` env vars."""
    parser.add_argument("nodes", nargs="*", metavar="NODE_URL",
                        help="base URLs of the `agloc serve` nodes, e.g. http://node-1:8000 (or AGLOC_ROUTER_NODES)")
    parser.add_argument("--host", help="bind address (default 127.0.0.1, AGLOC_ROUTER_HOST)")
    parser.add_argument("--port", type=int, help="port (default 8080, AGLOC_ROUTER_PORT)")
    parser.add_argument("--timeout", type=float, dest="timeout_s", help="seconds to wait for a node (default 120)")
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])


def run_route(args: argparse.Namespace) -> int:
    """Serve the router (:mod:`service.router`) with uvicorn."""
    import uvicorn
    from pydantic import ValidationError

    from service.router import RouterSettings, create_router

    overrides = {"nodes": args.nodes or None, "host": args.host, "port": args.port, "timeout_s": args.timeout_s}
    try:
        settings = RouterSettings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        print(f"agloc route: error: invalid settings: {exc}", file=sys.stderr)
        return 2
    if not settings.nodes:
        print("agloc route: error: no nodes (agloc route NODE_URL... or AGLOC_ROUTER_NODES)", file=sys.stderr)
        return 2
    print(f"agloc route: {len(settings.nodes)} nodes on http://{settings.host}:{settings.port}", file=sys.stderr)
    uvicorn.run(create_router(settings), host=settings.host, port=settings.port, log_level=args.log_level)
    return 0


# -- agloc localize (client) ------------------------------------------------------------------------------
def configure_localize(parser: argparse.ArgumentParser) -> None:
    """Arguments of the ``agloc localize SCAN... --url URL`` client; ``AGLOC_URL`` / ``AGLOC_API_KEY`` are read when
    it runs (:class:`service.settings.ClientSettings`), not when the parser is built."""
    parser.add_argument("scans", nargs="+", type=Path, metavar="SCAN", help="PLY/PCD/LAS/LAZ scans in the sensor frame")
    parser.add_argument("--url", help=f"service URL (default: AGLOC_URL, else {DEFAULT_URL})")
    parser.add_argument("--top-k", type=int, default=5)
    parser.add_argument("--rerank", default=None, help="er, none, alpha_qe or superglobal (default: the service's, "
                        "the one its model card was calibrated with)")
    parser.add_argument("--er-k", "--k", dest="er_k", type=int, help="ER's k, the Expanded Reciprocal neighbourhood size (the API's k;"
                        " default: the store's)")
    parser.add_argument("--prior", nargs=3, type=float, metavar=("LAT", "LON", "RADIUS_M"), help="search only near here")
    parser.add_argument("--batch", action="store_true", help="send all scans in one /localize/batch (re-ranked jointly)")
    parser.add_argument("--no-verify", action="store_true", help="retrieval only: no registration, no pose")
    parser.add_argument("--api-key", help="API key (default: AGLOC_API_KEY)")
    parser.add_argument("--json", action="store_true", help="print the JSON answers")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per request")


def format_result(name: str, res: dict[str, Any]) -> str:
    """A localisation answer as a plain-text table."""
    lines = [f"{name}"]
    est = res.get("estimate")
    if est:
        lines.append(
            f"  estimate: lat {est['lat']:.6f} lon {est['lon']:.6f}  (E {est['easting']:.1f} N {est['northing']:.1f}"
            f" EPSG:{est['epsg']})  ±{est['radius_m']:.0f} m (90 %)  confidence {est['confidence']:.2f}"
        )
        lines.append(f"  {est['note']}")
    else:
        lines.append("  estimate: none (no indexed tile inside the prior)")
    pose = res.get("pose")
    if pose:
        lines.append(
            f"  pose: E {pose['easting']:.2f} N {pose['northing']:.2f} heading {pose['heading_deg']:.1f}°  "
            f"±{pose['radius_m']:.1f} m ±{pose['heading_sigma_deg']:.1f}° (90 %)  score {pose['score']:.3f} "
            f"ratio {pose['peak_ratio']:.2f}  {'verified' if pose['verified'] else 'NOT verified'} ({pose['mode']})"
        )
    lines.append(f"  {'rank':>4} {'tile_id':<36} {'distance':>9} {'init':>5} {'lat':>11} {'lon':>12}")
    for m in res.get("matches", []):
        lines.append(
            f"  {m['rank']:>4} {m['tile_id']:<36} {m['distance']:>9.4f} {m['initial_rank']:>5} {m['lat']:>11.6f} {m['lon']:>12.6f}"
        )
    t = res.get("timing_ms", {})
    lines.append("  timing ms: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    return "\n".join(lines)


def run_localize(args: argparse.Namespace) -> int:
    """POST each scan (or all, with --batch) and print tables or JSON; exit 1 on any HTTP error."""
    import httpx
    from pydantic import ValidationError

    from service.settings import ClientSettings

    try:
        client_settings = ClientSettings(**{k: v for k, v in {"url": args.url, "api_key": args.api_key}.items()
                                            if v is not None})
    except ValidationError as exc:
        print(f"agloc localize: error: invalid settings: {exc}", file=sys.stderr)
        return 2
    params: dict[str, Any] = {"top_k": args.top_k, "verify": not args.no_verify}
    if args.rerank is not None:
        params["rerank"] = args.rerank
    if args.er_k is not None:
        params["k"] = args.er_k  # the HTTP name of ER's k
    if args.prior:
        params.update(prior_lat=args.prior[0], prior_lon=args.prior[1], prior_radius_m=args.prior[2])
    headers = {"X-API-Key": client_settings.api_key} if client_settings.api_key else {}
    for p in args.scans:
        if not p.is_file():
            print(f"agloc localize: error: {p}: no such file", file=sys.stderr)
            return 2
    url = (client_settings.url or DEFAULT_URL).rstrip("/")
    answers: list[tuple[str, dict[str, Any]]] = []
    status = 0
    try:
        with httpx.Client(timeout=args.timeout, headers=headers) as client:
            if args.batch:
                files = [("files", (p.name, p.read_bytes())) for p in args.scans]
                r = client.post(f"{url}/localize/batch", params=params, files=files)
                if r.status_code != 200:
                    print(f"agloc localize: error: HTTP {r.status_code}: {_detail(r)}", file=sys.stderr)
                    return 1
                answers = [(str(p), res) for p, res in zip(args.scans, r.json()["results"], strict=True)]
            else:
                for p in args.scans:
                    r = client.post(f"{url}/localize", params=params, files={"file": (p.name, p.read_bytes())})
                    if r.status_code != 200:
                        print(f"agloc localize: error: {p}: HTTP {r.status_code}: {_detail(r)}", file=sys.stderr)
                        status = 1
                        continue
                    answers.append((str(p), r.json()))
    except httpx.HTTPError as exc:
        print(f"agloc localize: error: cannot reach {url}: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({name: res for name, res in answers} if len(answers) != 1 else answers[0][1], indent=2))
    else:
        print("\n\n".join(format_result(name, res) for name, res in answers))
    return status


def _detail(r: Any) -> str:
    try:
        return str(r.json()["detail"])
    except Exception:
        return r.text[:200]


# -- agloc openapi ------------------------------------------------------------------------------------------
def configure_openapi(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc openapi``."""
    parser.add_argument("--out", type=Path, default=Path("openapi/openapi.json"), help="where to write (default openapi/openapi.json)")
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when the file differs from the app")


def openapi_text() -> str:
    """The app's OpenAPI document as stable JSON text (independent of settings and of any store)."""
    from service.app import create_app
    from service.settings import ServiceSettings

    return json.dumps(create_app(ServiceSettings(_env_file=None)).openapi(), indent=2, sort_keys=True) + "\n"


def run_openapi(args: argparse.Namespace) -> int:
    """Write (or --check) the OpenAPI document."""
    text = openapi_text()
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if json.loads(current or "null") != json.loads(text):
            print(f"agloc openapi: {args.out} differs from the app; run `agloc openapi --out {args.out}`", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"agloc openapi: wrote {args.out}", file=sys.stderr)
    return 0
