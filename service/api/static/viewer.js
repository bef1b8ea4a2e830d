// irfix map viewer: a flight's raw fixes (coloured by status), their footprints and 95 % error
// ellipses, the smoothed track with its ellipses, over the reference imagery from /tiles.
// Data: GET /references, GET /trajectory/{flight}; live: EventSource on
// /flights/{flight}/events (a "fix" event adds the fix and re-fetches the track, debounced).
// Every URL is relative to this page, so the service may sit under a path prefix.
"use strict";
(function () {
  const COLOURS = { ok: "#1a9641", low_confidence: "#f29e0c", no_match: "#d7191c",
                    out_of_coverage: "#6d6d6d" };
  const OTHER = "#7b3294";
  const TRACK = "#2b6cd4";
  const K95 = Math.sqrt(5.991);  // 95 % of a 2-D Gaussian: χ²(2) quantile
  const EARTH_M = 6378137;
  const REFETCH_MS = 600;
  const DRAW_MS = 100;
  const EMPTY_PNG = "data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAQAAAC1HAwCAAAAC0lEQVR42mNkYAAAAAYAAjCB0C8AAAAASUVORK5CYII=";

  const mapEl = document.getElementById("map");
  const statusEl = document.getElementById("status");
  const flight = new URLSearchParams(location.search).get("flight");
  document.getElementById("flight-input").value = flight || "";

  const map = L.map(mapEl);  // whole zoom levels: fractional ones leave hairline tile seams
  map.attributionControl.setPrefix("Leaflet");
  L.control.scale({ imperial: false }).addTo(map);
  // drawing order, bottom to top, whatever order the layers arrive in
  ["footprints", "ellipses", "track", "fixes"].forEach((name, i) => {
    map.createPane(name).style.zIndex = String(410 + 10 * i);
  });
  const groups = {
    footprints: L.featureGroup().addTo(map),
    fixEllipses: L.featureGroup().addTo(map),
    trackEllipses: L.featureGroup().addTo(map),
    track: L.featureGroup().addTo(map),
    fixes: L.featureGroup().addTo(map),
  };
  L.control.layers(null, {
    "frame footprints": groups.footprints, "fix 95 % ellipses": groups.fixEllipses,
    "track 95 % ellipses": groups.trackEllipses, "smoothed track": groups.track,
    "raw fixes": groups.fixes,
  }, { collapsed: true }).addTo(map);

  const state = { fixes: new Map(), track: [], fitted: false, refBounds: null, timer: null,
                  drawTimer: null, live: "off", progress: null };

  function colour(status) { return COLOURS[status] || OTHER; }

  function text(tag, content, cls) {
    const el = document.createElement(tag);
    if (cls) el.className = cls;
    if (content !== undefined) el.textContent = content;
    return el;
  }

  function popup(rows) {
    const dl = text("dl", undefined, "popup");
    for (const [k, v] of rows) {
      if (v === undefined || v === null || v === "") continue;
      dl.append(text("dt", k), text("dd", String(v)));
    }
    return dl;
  }

  function num(v, digits) { return typeof v === "number" ? v.toFixed(digits) : v; }

  // the 95 % ellipse of a 2×2 east/north covariance (m²) around lat/lon, as a lat/lon ring
  function ellipse(lat, lon, cov, steps) {
    if (!Array.isArray(cov) || cov.length !== 2) return null;
    const a = cov[0][0], b = (cov[0][1] + cov[1][0]) / 2, d = cov[1][1];
    if (![a, b, d].every(Number.isFinite)) return null;
    const mean = (a + d) / 2, diff = Math.sqrt(((a - d) / 2) ** 2 + b * b);
    const l1 = Math.max(mean + diff, 0), l2 = Math.max(mean - diff, 0);
    const theta = 0.5 * Math.atan2(2 * b, a - d);  // major axis angle from east
    const r1 = K95 * Math.sqrt(l1), r2 = K95 * Math.sqrt(l2);
    const mPerLat = Math.PI * EARTH_M / 180, mPerLon = mPerLat * Math.cos(lat * Math.PI / 180);
    const ring = [];
    for (let i = 0; i < steps; i++) {
      const t = 2 * Math.PI * i / steps;
      const u = r1 * Math.cos(t), v = r2 * Math.sin(t);
      const east = u * Math.cos(theta) - v * Math.sin(theta);
      const north = u * Math.sin(theta) + v * Math.cos(theta);
      ring.push([lat + north / mPerLat, lon + east / mPerLon]);
    }
    return ring;
  }

  // where a fix is drawn: its own position, else (no match) its prior, else nowhere
  function position(fix) {
    if (Number.isFinite(fix.lat) && Number.isFinite(fix.lon)) return [fix.lat, fix.lon, false];
    const p = fix.prior || {};
    if (Number.isFinite(p.lat) && Number.isFinite(p.lon)) return [p.lat, p.lon, true];
    return null;
  }

  function drawFixes() {
    groups.fixes.clearLayers();
    groups.footprints.clearLayers();
    groups.fixEllipses.clearLayers();
    const fixes = [...state.fixes.values()].sort((p, q) => (p.t ?? 0) - (q.t ?? 0));
    const counts = {};
    let drawn = 0;
    for (const fix of fixes) {
      counts[fix.status] = (counts[fix.status] || 0) + 1;
      const pos = position(fix);
      if (pos === null) continue;
      const [lat, lon, atPrior] = pos;
      const c = colour(fix.status);
      if (Array.isArray(fix.footprint) && fix.footprint.length >= 3) {
        L.polygon(fix.footprint.map(([x, y]) => [y, x]), { pane: "footprints", color: c,
          weight: 1, opacity: 0.7, fillOpacity: 0.04, interactive: false })
          .addTo(groups.footprints);
      }
      const ring = atPrior ? null : ellipse(lat, lon, fix.covariance_m, 48);
      if (ring) {
        L.polygon(ring, { pane: "ellipses", color: c, weight: 1, fillOpacity: 0.15,
          interactive: false }).addTo(groups.fixEllipses);
      }
      L.circleMarker([lat, lon], { pane: "fixes", radius: 5, color: atPrior ? c : "#fff",
        weight: atPrior ? 2 : 1,
        dashArray: atPrior ? "2 3" : null, fillColor: c, fillOpacity: atPrior ? 0 : 0.95 })
        .bindPopup(popup([["frame", fix.frame_id], ["status", fix.status],
          ["reason", fix.reason], ["time", fix.time], ["σ (m)", num(fix.sigma_m, 2)],
          ["inliers", fix.inliers], ["heading (°)", num(fix.heading_deg, 1)],
          ["drawn at", atPrior ? "its prior (no position)" : "its fix"]]))
        .addTo(groups.fixes);
      drawn += 1;
    }
    mapEl.dataset.fixCount = String(drawn);
    mapEl.dataset.fixTotal = String(fixes.length);
    legend.update(counts);
    return drawn;
  }

  function drawTrack() {
    groups.track.clearLayers();
    groups.trackEllipses.clearLayers();
    const pts = state.track;
    if (pts.length >= 2) {
      L.polyline(pts.map((p) => [p.lat, p.lon]), { pane: "track", color: TRACK, weight: 3,
        opacity: 0.9 })
        .addTo(groups.track);
    }
    for (const p of pts) {
      const ring = ellipse(p.lat, p.lon, p.position_cov_m2, 36);
      if (ring) {
        L.polygon(ring, { pane: "ellipses", color: TRACK, weight: 1, dashArray: "3 3",
          fill: false, interactive: false }).addTo(groups.trackEllipses);
      }
      L.circleMarker([p.lat, p.lon], { pane: "track", radius: 2.5, color: TRACK, weight: 1,
        fillOpacity: 1 })
        .bindPopup(popup([["track point", p.frame_id], ["time", p.time],
          ["σ (m)", num(p.sigma_m, 2)], ["speed (m/s)", num(p.speed_mps, 2)],
          ["placed by", p.source], ["gated", p.gated ? "yes (fix rejected)" : ""]]))
        .addTo(groups.track);
    }
    mapEl.dataset.trackPoints = String(pts.length);
  }

  const legend = L.control({ position: "bottomright" });
  legend.onAdd = function () {
    this.div = text("div", undefined, "legend");
    return this.div;
  };
  legend.update = function (counts) {
    const div = this.div;
    div.replaceChildren();
    const statuses = new Set([...Object.keys(COLOURS), ...Object.keys(counts)]);
    for (const s of statuses) {
      const row = text("div");
      const dot = text("i");
      dot.style.background = colour(s);
      row.append(dot, `${s.replaceAll("_", " ")}: ${counts[s] || 0}`);
      div.append(row);
    }
    const track = text("div");
    const line = text("i", undefined, "line");
    line.style.background = TRACK;
    track.append(line, "smoothed track");
    const ring = text("div");
    const r = text("i", undefined, "ring");
    r.style.color = TRACK;
    ring.append(r, "95 % ellipses");
    div.append(track, ring);
  };
  legend.addTo(map);
  legend.update({});

  function showStatus() {
    if (!flight) {
      statusEl.textContent = "choose a flight id";
      return;
    }
    const n = state.fixes.size;
    let s = `flight ${flight}: ${n} fix${n === 1 ? "" : "es"}, ${state.track.length} track points`;
    if (state.progress) {
      const p = state.progress;
      s += ` · job ${p.state} ${p.done}/${p.total}`;
    }
    s += state.live === "open" ? " · live" : state.live === "unavailable" ? " · not live" : "";
    statusEl.textContent = s;
  }

  function fit() {
    const b = L.latLngBounds([]);
    for (const g of [groups.fixes, groups.track, groups.footprints]) {
      const gb = g.getBounds();
      if (gb.isValid()) b.extend(gb);
    }
    if (b.isValid()) {
      map.fitBounds(b.pad(0.15), { maxZoom: 19 });
      state.fitted = true;
    } else if (state.refBounds) {
      map.fitBounds(state.refBounds);
    } else {
      map.setView([0, 0], 2);
    }
  }

  async function getJSON(url) {
    const r = await fetch(url, { headers: { Accept: "application/json" } });
    const body = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(body.detail || `${r.status} ${r.statusText}`);
    return body;
  }

  async function loadReferences() {
    const refs = await getJSON("references");
    const bounds = L.latLngBounds([]);
    let native = 0;
    for (const ref of refs) {
      const [w, s, e, n] = ref.lonlat_bounds;
      bounds.extend([[s, w], [n, e]]);
      const lat = (s + n) / 2;
      const z = Math.log2(156543.034 * Math.cos(lat * Math.PI / 180) / ref.gsd_m);
      native = Math.max(native, Math.min(Math.ceil(z), 24));
    }
    if (!refs.length) return;
    state.refBounds = bounds;
    L.tileLayer("tiles/{z}/{x}/{y}.png", {
      bounds, maxNativeZoom: native, maxZoom: native + 3, tileSize: 256,
      errorTileUrl: EMPTY_PNG, attribution: "reference: " + refs.map((r) => r.name).join(", "),
    }).addTo(map).bringToBack();
    map.setMaxZoom(native + 3);
  }

  async function loadTrajectory() {
    const data = await getJSON(`trajectory/${encodeURIComponent(flight)}`);
    state.fixes = new Map(data.fixes.map((f) => [String(f.frame_id), f]));
    state.track = data.track || [];
    drawFixes();
    drawTrack();
    if (!state.fitted) fit();
    showStatus();
  }

  // a burst of events (the stream first replays the flight's log) is drawn once
  function scheduleDraw() {
    if (state.drawTimer) return;
    state.drawTimer = setTimeout(() => {
      state.drawTimer = null;
      drawFixes();
      if (!state.fitted) fit();
      showStatus();
    }, DRAW_MS);
  }

  function scheduleRefetch() {
    clearTimeout(state.timer);
    state.timer = setTimeout(() => {
      loadTrajectory().catch((e) => console.warn("trajectory re-fetch failed:", e));
    }, REFETCH_MS);
  }

  function setLive(live) {
    state.live = live;
    mapEl.dataset.live = live;
    showStatus();
  }

  function connect() {
    if (!window.EventSource) return setLive("unavailable");
    const es = new EventSource(`flights/${encodeURIComponent(flight)}/events`);
    es.addEventListener("open", () => setLive("open"));
    es.addEventListener("fix", (ev) => {
      let fix;
      try { fix = JSON.parse(ev.data); } catch (e) { return; }
      if (!fix || fix.frame_id === undefined) return;
      state.fixes.set(String(fix.frame_id), fix);
      scheduleDraw();
      scheduleRefetch();
    });
    es.addEventListener("progress", (ev) => {
      try { state.progress = JSON.parse(ev.data); } catch (e) { return; }
      showStatus();
    });
    // a non-200 answer (no such stream) closes it for good; otherwise the browser reconnects
    // by itself, sending Last-Event-ID
    es.addEventListener("error", () => {
      setLive(es.readyState === EventSource.CLOSED ? "unavailable" : "reconnecting");
    });
  }

  async function main() {
    try {
      await loadReferences();
    } catch (e) {
      statusEl.textContent = `references: ${e.message}`;
    }
    if (!flight) {
      fit();
      showStatus();
      mapEl.dataset.state = "ready";
      return;
    }
    try {
      await loadTrajectory();
    } catch (e) {
      fit();
      statusEl.textContent = `flight ${flight}: ${e.message}`;
      mapEl.dataset.state = "error";
      return;
    }
    mapEl.dataset.state = "ready";
    connect();
  }

  main();
})();
