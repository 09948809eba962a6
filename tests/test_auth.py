"""API keys (constant-time match), the per-key rate limit (429 + Retry-After) and CORS (off unless set)."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from service_fixtures import LiveServer

from service.app import Resources, create_app
from service.auth import RateLimiter, key_allowed, matching_key, presented_keys
from service.settings import ServiceSettings


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_matching_key_compares_every_pair() -> None:
    keys = ["alpha-key", "beta"]
    assert matching_key(["nope", "beta"], keys) == "beta"
    assert matching_key(["alpha-key"], keys) == "alpha-key"
    assert matching_key(["alpha"], keys) is None  # a prefix is no match
    assert matching_key(["alpha-key-longer"], keys) is None
    assert matching_key([], keys) is None and not key_allowed(["x"], keys)
    assert matching_key(["ünïcode"], ["ünïcode"]) == "ünïcode"


def test_presented_keys_from_both_headers() -> None:
    headers = [(b"x-api-key", b" k1 "), (b"authorization", b"Bearer k2"), (b"authorization", b"Basic zzz")]
    assert presented_keys(headers) == ["k1", "k2"]


def test_rate_limiter_bucket() -> None:
    clock = FakeClock()
    rl = RateLimiter(60, 3, clock=clock)  # one per second, three at once
    assert [rl.acquire("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    wait = rl.acquire("a")
    assert wait == pytest.approx(1.0)
    assert rl.acquire("b") == 0.0  # buckets are per identity
    clock.t += 1.0
    assert rl.acquire("a") == 0.0 and rl.acquire("a") > 0
    clock.t += 100.0
    assert [rl.acquire("a") for _ in range(3)] == [0.0, 0.0, 0.0]  # refills to the burst, not beyond
    assert rl.acquire("a") > 0
    with pytest.raises(ValueError):
        RateLimiter(0, 1)


def test_rate_limiter_bounds_identities() -> None:
    rl = RateLimiter(60, 1, max_identities=10, clock=FakeClock())
    for i in range(100):
        rl.acquire(f"id{i}")
    assert len(rl._buckets) == 10  # noqa: SLF001


@pytest.fixture(scope="module")
def limited(shared_resources: Resources) -> Iterator[LiveServer]:
    settings = ServiceSettings(api_keys="k1,k2", rate_limit_per_min=1, rate_limit_burst=2, parse_sandbox=False)
    with LiveServer(create_app(settings, resources=shared_resources)) as srv:
        yield srv


def test_rate_limit_per_key_429_with_retry_after(limited: LiveServer) -> None:
    with httpx.Client(base_url=limited.url, timeout=10) as c:
        ok = [c.get("/coverage", headers={"X-API-Key": "k1"}).status_code for _ in range(2)]
        assert ok == [200, 200]
        r = c.get("/coverage", headers={"X-API-Key": "k1"})
        assert r.status_code == 429 and "AGLOC_RATE_LIMIT_PER_MIN" in r.json()["detail"]
        assert 1 <= int(r.headers["Retry-After"]) <= 60
        assert c.get("/coverage", headers={"Authorization": "Bearer k2"}).status_code == 200  # another key
        assert c.get("/coverage", headers={"X-API-Key": "wrong"}).status_code == 401  # 401 before the limit
        assert all(c.get("/healthz").status_code == 200 for _ in range(5))  # health is exempt


def test_rate_limit_off_by_default_and_cors_off(shared_resources: Resources) -> None:
    with LiveServer(create_app(ServiceSettings(parse_sandbox=False), resources=shared_resources)) as srv:
        with httpx.Client(base_url=srv.url, timeout=10) as c:
            codes = {c.get("/coverage", headers={"Origin": "https://evil.example"}).status_code for _ in range(15)}
            assert codes == {200}
            r = c.get("/coverage", headers={"Origin": "https://evil.example"})
            assert "access-control-allow-origin" not in r.headers
            pre = c.options("/localize", headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"})
            assert "access-control-allow-origin" not in pre.headers


def test_cors_when_configured(shared_resources: Resources) -> None:
    settings = ServiceSettings(cors_origins="https://app.example", api_keys="k1", parse_sandbox=False)
    with LiveServer(create_app(settings, resources=shared_resources)) as srv:
        with httpx.Client(base_url=srv.url, timeout=10) as c:
            pre = c.options(
                "/localize",
                headers={"Origin": "https://app.example", "Access-Control-Request-Method": "POST",
                         "Access-Control-Request-Headers": "x-api-key"},
            )
            assert pre.status_code == 200  # the preflight needs no key
            assert pre.headers["access-control-allow-origin"] == "https://app.example"
            r = c.get("/coverage", headers={"Origin": "https://app.example", "X-API-Key": "k1"})
            assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://app.example"
            other = c.get("/coverage", headers={"Origin": "https://evil.example", "X-API-Key": "k1"})
            assert "access-control-allow-origin" not in other.headers
