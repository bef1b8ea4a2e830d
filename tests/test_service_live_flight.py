"""A flight sent frame by frame (``POST /localize`` with a ``flight_id``, real uvicorn) runs as
a sequence, as a batch upload does: each frame's odometry step from the frame before it, the
track's prediction warping the next frame (``diagnostics.tracked``), and frames that arrive
late localized on their own prior without disturbing the sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from lab.bench import flights as fb
from lab.bench.flightsim import FlightPlan, Leg, RefImage
from service.api.app import create_app
from service.api.live import LiveServer
from service.settings import Settings
from service.trajectory import flight_track
from tests.conftest_flights import CAMERA, synthetic_reference
from tiles.extract import load_extractor


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> RefImage:
    return synthetic_reference(tmp_path_factory.mktemp("ref"))


def _form(prior: Any, name: str, t: float, flight: str) -> dict[str, str]:
    fields = {"lat": prior.lat, "lon": prior.lon, "prior_sigma_m": prior.sigma_m,
              "altitude_m": prior.altitude_m, "heading_deg": prior.heading_deg,
              "hfov_deg": prior.hfov_deg, "flight_id": flight, "frame_id": name,
              "timestamp": t}
    return {k: repr(float(v)) if isinstance(v, float) else str(v)
            for k, v in fields.items() if v is not None}


def test_frames_sent_one_by_one_are_tracked_as_a_sequence(reference: RefImage,
                                                          tmp_path: Path) -> None:
    plan = FlightPlan("live", "synthetic", 8.0, 1.0, (-25.0, 10.0), 60.0,
                      (Leg(3.0), Leg(4.0, 10.0)), CAMERA, seed=5)
    flight = fb.prepare(plan, reference, tmp_path / "work", None)
    n = len(flight.frames)
    assert n >= 7
    cache = fb.cache_for(flight.reference_tif, load_extractor("sift"), tmp_path / "work")
    rng = np.random.default_rng(0)
    settings = Settings(caches=(cache,), db=tmp_path / "db.sqlite", model="sift")
    names = [fb.frame_id(plan, f) for f in flight.frames]
    times = [fb.T0 + f.t_s for f in flight.frames]
    with LiveServer(create_app(settings)) as server, \
            httpx.Client(base_url=server.url, timeout=60) as http:
        fixes = []
        for k in range(n):
            prior = fb.cold_prior(plan, flight.frames, k, rng, flight.ref.local_crs)
            r = http.post("/localize", data=_form(prior, names[k], times[k], "live"),
                          files={"frame": (names[k], flight.blobs[k], "image/png")})
            assert r.status_code == 200, r.text
            fixes.append(r.json())
        # a frame that arrives late (earlier than the latest): localized on its own prior
        late = fb.cold_prior(plan, flight.frames, 2, rng, flight.ref.local_crs)
        r = http.post("/localize", data=_form(late, "late.png", times[2] + 0.5, "live"),
                      files={"frame": ("late.png", flight.blobs[2], "image/png")})
        assert r.status_code == 200 and "odometry" not in r.json(), r.text
        stored = http.get("/trajectory/live").json()
    assert "odometry" not in fixes[0]
    for k in range(1, n):
        odo = fixes[k]["odometry"]
        assert odo["from_frame"] == names[k - 1] and "d_east_m" in odo, (k, odo)
    assert all(fixes[k]["odometry"].get("features") == "engine:sift" for k in range(2, n))
    tracked = [k for k in range(1, n) if (fixes[k]["diagnostics"].get("tracked") or {})
               .get("accepted")]
    assert tracked == list(range(1, n)), [f["diagnostics"].get("tracked") for f in fixes]
    assert all(f["status"] == "ok" for f in fixes)
    rows = fb.score("sift", plan, "live", flight.frames, fixes, flight_track(fixes),
                    {}, flight.gap)
    assert max(r.fix_error_m or 99.0 for r in rows) < 1.0
    assert max(r.track_error_m or 99.0 for r in rows) < 1.0
    assert len(stored["fixes"]) == n + 1  # the late frame is stored too
