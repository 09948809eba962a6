"""The map page in a real browser: headless Chromium from the system packages (``apt-get install chromium``)
driven by Playwright for Python (``executable_path``; Playwright's own browser download is not used).

One live server (API key required) over the shared synthetic store with rasters. The test loads ``/``, enters
the key, waits for raster map tiles with opaque pixels, uploads a scan through the file input, waits for the
pose marker and checks it against ``/localize``'s answer for the same file (position and where it is drawn),
uploads a corrupt file, a text file and one over the size limit and checks the API's messages (422, 415, 413)
on the page, then two scans at once (a batch and a track).
Screenshots go to ``.cache/screenshots/`` (git-ignored); ``docs/map-page-answer.jpg`` and
``docs/map-page-track.jpg`` in the README are copies of this test's.

Without Chromium or Playwright the test is skipped with the reason, except in CI (``CI`` set), where it
fails: ``.ci/run`` installs both.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_fixtures import LiveServer, ground_scan, ply_bytes, shared_raster_world_and_store, tile_centers

from service.app import Resources, create_app
from service.settings import ServiceSettings

REPO = Path(__file__).resolve().parents[1]
SHOTS = REPO / ".cache" / "screenshots"
KEY = "page-key"
TIMEOUT_MS = 60_000
MAX_UPLOAD_MB = 1.5
"""Upload limit of the test's server: the scans (~0.5 MB) pass, a 2 MB file gets the 413."""

OPAQUE_TILES_JS = """() => Array.from(document.querySelectorAll('.leaflet-tile-pane img.leaflet-tile-loaded'))
  .filter((img) => {
    const c = document.createElement('canvas');
    c.width = img.naturalWidth; c.height = img.naturalHeight;
    if (!c.width) return false;
    const g = c.getContext('2d');
    g.drawImage(img, 0, 0);
    const a = g.getImageData(0, 0, c.width, c.height).data;
    let opaque = 0;
    for (let i = 3; i < a.length; i += 4) if (a[i] > 0) opaque++;
    return opaque > a.length / 40;
  }).length"""


def _chromium() -> str | None:
    """The system Chromium: ``AGLOC_CHROMIUM`` or ``chromium`` / ``chromium-browser`` on PATH."""
    return os.environ.get("AGLOC_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


def _missing(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (required in CI: .ci/run installs it)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright is not installed (pip install -e '.[test]')")
    exe = _chromium()
    if exe is None:
        _missing("no system Chromium (apt-get install chromium, or set AGLOC_CHROMIUM)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(raster_resources: Resources) -> Iterator[LiveServer]:
    settings = ServiceSettings(api_keys=KEY, max_upload_mb=MAX_UPLOAD_MB, linger_s=2.0)
    with LiveServer(create_app(settings, resources=raster_resources)) as srv:
        yield srv


def _scan_file(tmp: Path, name: str, i: int, yaw_deg: float) -> Path:
    world, _ = shared_raster_world_and_store()
    e, n = tile_centers(world)[i]
    path = tmp / name
    path.write_bytes(ply_bytes(ground_scan(world, e, n, yaw_rad=math.radians(yaw_deg))))
    return path


def _load_with_key(page: Any, url: str) -> None:
    """Load the page: it says the API wants a key, then shows the store, opaque raster tiles and the coverage
    polygon once the key is entered."""
    page.goto(f"{url}/")
    page.locator(".msg.error", has_text="HTTP 401").first.wait_for()
    page.fill("#api-key", KEY)
    page.press("#api-key", "Enter")
    page.locator("#store-info", has_text="testville: 25 tiles").wait_for()
    page.wait_for_function(f"window.agloc.tilesLoaded && ({OPAQUE_TILES_JS})() >= 1")
    assert page.evaluate(f"({OPAQUE_TILES_JS})()") >= 1
    assert page.locator(".leaflet-overlay-pane path.leaflet-interactive").count() >= 1  # the coverage polygon


def _check_answer_shown(page: Any, api: httpx.Client, scan: Path) -> None:
    """The page's first pose, its marker and its result card against ``/localize``'s answer for ``scan``."""
    answer = api.post("/localize", params={"top_k": 5, "scan_points": 2000},
                      files={"file": (scan.name, scan.read_bytes())}).json()
    want = answer["pose"]
    shown = page.evaluate("(() => { const p = window.agloc.poses[0]; return {lat: p.lat, lon: p.lon,"
                          " heading: p.heading_deg}; })()")
    assert shown["lat"] == pytest.approx(want["lat"], abs=1e-9)
    assert shown["lon"] == pytest.approx(want["lon"], abs=1e-9)
    assert shown["heading"] == pytest.approx(want["heading_deg"], abs=1e-6)
    page.wait_for_timeout(400)  # the pan to the answer has settled
    page.wait_for_function("window.agloc.tilesLoaded")
    drawn = page.evaluate(
        "(([lat, lon]) => { const m = window.agloc.map; const p = m.latLngToContainerPoint([lat, lon]);"
        " const r = m.getContainer().getBoundingClientRect(); return [p.x + r.left, p.y + r.top]; })",
        [want["lat"], want["lon"]])
    box = page.locator(".pose-marker").first.bounding_box()
    assert box is not None
    assert abs(box["x"] + box["width"] / 2 - drawn[0]) < 2 and abs(box["y"] + box["height"] / 2 - drawn[1]) < 2
    card = page.locator(".result").first
    verified = "verified" if want["verified"] else "unverified"  # the page says what the API says
    assert card.locator(".state").inner_text() == verified
    assert card.locator(".words").inner_text().startswith("Verified pose" if want["verified"] else "Unverified")
    rows = card.locator("tr:has(td)")  # the top-k tiles with their scores, in the API's order
    assert [rows.nth(i).locator("td").nth(1).inner_text() for i in range(rows.count())] == [
        m["tile_id"] for m in answer["matches"]]


def _check_error_messages(page: Any, api: httpx.Client, tmp: Path) -> None:
    """A corrupt file, a file that is no point cloud, one over the size limit: the API's messages (422, 415,
    413) on the page."""
    bad = {
        "broken.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 5000\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n" + b"\x00" * 100,
        "notes.txt": b"not a point cloud\n" * 20,
        "huge.ply": b"ply\n" + b"\x00" * int(MAX_UPLOAD_MB * 1.4e6),
    }
    for (name, data), status in zip(bad.items(), (422, 415, 413), strict=True):
        (tmp / name).write_bytes(data)
        got = api.post("/localize", files={"file": (name, data)})
        assert got.status_code == status
        detail = got.json()["detail"]
        page.set_input_files("#file-input", str(tmp / name))
        msg = page.locator(".msg.error", has_text=f"HTTP {status}").first
        msg.wait_for()
        want_text = f"HTTP {status}: {detail}"
        assert msg.inner_text() == (want_text if name in detail else f"{name}: {want_text}")


def test_map_page_in_chromium(browser: Any, server: LiveServer, tmp_path: Path) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.set_default_timeout(TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))

    _load_with_key(page, server.url)
    timings["load"] = time.perf_counter() - t0
    page.screenshot(path=str(SHOTS / "map-page-coverage.jpg"), type="jpeg", quality=80)

    # one scan through the file input: the marker where /localize puts the pose
    scan = _scan_file(tmp_path, "scan_a.ply", 12, 35.0)
    t1 = time.perf_counter()
    page.set_input_files("#file-input", str(scan))
    page.wait_for_function("window.agloc.poses.length === 1")
    page.locator(".pose-marker").first.wait_for(state="visible")
    timings["localize"] = time.perf_counter() - t1
    with httpx.Client(base_url=server.url, timeout=60, headers={"X-API-Key": KEY}) as api:
        _check_answer_shown(page, api, scan)
        page.screenshot(path=str(SHOTS / "map-page-answer.jpg"), type="jpeg", quality=80)
        _check_error_messages(page, api, tmp_path)

    # two scans at once: one batch, two more poses, a track through all three
    more = [_scan_file(tmp_path, "scan_b.ply", 7, -60.0), _scan_file(tmp_path, "scan_c.ply", 17, 150.0)]
    t2 = time.perf_counter()
    page.set_input_files("#file-input", [str(p) for p in more])
    page.wait_for_function("window.agloc.poses.length === 3")
    timings["batch of 2"] = time.perf_counter() - t2
    assert page.locator(".result").count() == 3
    page.evaluate("() => { window.agloc.map.setZoom(17.5); }")
    page.wait_for_timeout(600)
    page.wait_for_function("window.agloc.tilesLoaded")
    page.screenshot(path=str(SHOTS / "map-page-track.jpg"), type="jpeg", quality=80)
    assert errors == []
    timings["total"] = time.perf_counter() - t0
    print("map page timings (s): " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items()))
