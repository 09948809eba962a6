// agloc map page: the store's coverage and raster map, scans dropped on it localized through the API.
// Plain browser JavaScript on Leaflet (served by the app from the xstatic-leaflet package); no build step.
// Every API call sends the key entered once (X-API-Key) when there is one; errors are shown as messages.
"use strict";

const TOP_K = 5;
const SCAN_POINTS = 2000;
const FOOTPRINT_MIN_ZOOM = 16;
const RANK_COLOURS = ["#1a9850", "#91cf60", "#fee08b", "#fc8d59", "#d73027"];

const $ = (id) => document.getElementById(id);
const state = { key: sessionStorage.getItem("agloc-api-key") || "", tileSize: 100, track: [] };

class ApiError extends Error {
  constructor(status, detail) {
    super(`HTTP ${status}: ${detail}`);
    this.status = status;
  }
}

function authHeaders() {
  return state.key ? { "X-API-Key": state.key } : {};
}

async function getJSON(path) {
  const r = await fetch(path, { headers: authHeaders() });
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new ApiError(r.status, body.detail || r.statusText);
  return body;
}

function message(text, kind = "error") {
  const div = document.createElement("div");
  div.className = `msg ${kind}`;
  div.textContent = text;
  $("messages").prepend(div);
  return div;
}

function explain(err) {
  if (err.status === 401) $("api-key").focus();
  return err.message;
}

// -- the map -----------------------------------------------------------------------------------------
const map = L.map("map", { maxZoom: 22, zoomSnap: 0.5 }).setView([0, 0], 2);
const coverageLayer = L.layerGroup().addTo(map);
const footprintLayer = L.layerGroup().addTo(map);
const answerLayer = L.layerGroup().addTo(map);
const pointRenderer = L.canvas({ padding: 0.2 });
const trackLine = L.polyline([], { color: "#2d3a4a", weight: 2, dashArray: "6 4" }).addTo(map);
let rasterLayer = null;

// Leaflet's tile layer, but each tile is fetched with the API key and shown from a blob URL.
const KeyedTileLayer = L.TileLayer.extend({
  createTile(coords, done) {
    const img = document.createElement("img");
    img.alt = "";
    fetch(this.getTileUrl(coords), { headers: authHeaders() })
      .then((r) => (r.ok ? r.blob() : Promise.reject(new ApiError(r.status, "map tile"))))
      .then((blob) => {
        img.onload = () => done(null, img);
        img.onerror = () => done(new Error("undecodable map tile"), img);
        img.src = URL.createObjectURL(blob);
      })
      .catch((err) => done(err, img));
    return img;
  },
});

async function loadStore() {
  coverageLayer.clearLayers();
  if (rasterLayer) map.removeLayer(rasterLayer);
  rasterLayer = null;
  let cov;
  try {
    cov = await getJSON("coverage");
  } catch (err) {
    $("store-info").textContent = "no store";
    message(`coverage: ${explain(err)}`);
    return;
  }
  const p = cov.properties;
  state.tileSize = p.tile_size_m || 100;
  $("store-info").textContent = `${p.city}: ${p.tile_count} tiles, UTM ${p.utm_zone}, model ${p.model}`;
  const poly = L.geoJSON(cov, { style: { color: "#2d6cdf", weight: 2, fill: false } }).addTo(coverageLayer);
  map.fitBounds(poly.getBounds(), { padding: [20, 20] });
  try {
    const tj = await getJSON("maps/tilejson.json");
    const [w, s, e, n] = tj.bounds;
    rasterLayer = new KeyedTileLayer(tj.tiles[0], {
      maxNativeZoom: tj.maxzoom, maxZoom: 22, bounds: L.latLngBounds([s, w], [n, e]), attribution: tj.attribution,
    });
    rasterLayer.on("tileunload", (ev) => URL.revokeObjectURL(ev.tile.src));
    rasterLayer.on("loading", () => { window.agloc.tilesLoaded = false; });
    rasterLayer.on("load", () => { window.agloc.tilesLoaded = true; });
    rasterLayer.addTo(map).bringToBack();
  } catch (err) {
    message(`map tiles: ${explain(err)}`, err.status === 404 ? "info" : "error");
  }
  showFootprints();
}

let footprintRequest = 0;
async function showFootprints() {
  const ticket = ++footprintRequest;
  if (map.getZoom() < FOOTPRINT_MIN_ZOOM) {
    footprintLayer.clearLayers();
    return;
  }
  const b = map.getBounds();
  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v)).toFixed(6);
  const bbox = [clamp(b.getWest(), -180, 180), clamp(b.getSouth(), -90, 90),
    clamp(b.getEast(), -180, 180), clamp(b.getNorth(), -90, 90)].join(",");
  try {
    const fc = await getJSON(`tiles?bbox=${bbox}&limit=1000`);
    if (ticket !== footprintRequest) return;
    footprintLayer.clearLayers();
    L.geoJSON(fc, {
      style: { color: "#555", weight: 0.6, fill: false, opacity: 0.6 },
      onEachFeature: (f, layer) => layer.bindTooltip(f.id),
    }).addTo(footprintLayer);
  } catch (err) {
    if (ticket === footprintRequest) message(`tile footprints: ${explain(err)}`);
  }
}
map.on("moveend", showFootprints);

// -- uploads ----------------------------------------------------------------------------------------
function setProgress(label, fraction) {
  $("progress-box").classList.toggle("active", label !== null);
  $("progress-label").textContent = label || "";
  if (fraction === null) $("progress").removeAttribute("value");
  else $("progress").value = fraction;
}

function upload(url, form, label) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", url);
    for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
    xhr.upload.onprogress = (e) => setProgress(`uploading ${label}`, e.lengthComputable ? e.loaded / e.total : null);
    xhr.upload.onload = () => setProgress(`embedding and registering ${label}…`, null);
    xhr.onload = () => {
      let body = {};
      try { body = JSON.parse(xhr.responseText); } catch { /* not JSON: the status says enough */ }
      if (xhr.status >= 200 && xhr.status < 300) resolve(body);
      else reject(new ApiError(xhr.status, body.detail || xhr.statusText || "no detail"));
    };
    xhr.onerror = () => reject(new Error("network error: the service did not answer"));
    xhr.send(form);
  });
}

async function localizeFiles(files) {
  if (!files.length) return;
  const names = files.map((f) => f.name);
  const label = names.length === 1 ? names[0] : `${names.length} scans`;
  const form = new FormData();
  const query = `top_k=${TOP_K}&scan_points=${SCAN_POINTS}`;
  let url;
  if (files.length === 1) {
    form.append("file", files[0]);
    url = `localize?${query}`;
  } else {
    for (const f of files) form.append("files", f);
    url = `localize/batch?${query}`;
  }
  try {
    const body = await upload(url, form, label);
    const results = files.length === 1 ? [body] : body.results;
    results.forEach((res, i) => showAnswer(names[i], res));
  } catch (err) {
    const text = explain(err);
    message(text.includes(label) ? text : `${label}: ${text}`);  // the API's detail usually names the file
  } finally {
    setProgress(null, 0);
  }
}

// -- answers ----------------------------------------------------------------------------------------
function arrowIcon(headingDeg, verified) {
  const colour = verified ? "#1a7f37" : "#b35c00";
  const svg = `<svg width="28" height="28" viewBox="-14 -14 28 28" style="transform: rotate(${headingDeg}deg)">
    <circle r="5" fill="${colour}" stroke="#fff" stroke-width="2"/>
    <path d="M0,-14 L5,-4 L-5,-4 Z" fill="${colour}" stroke="#fff" stroke-width="1"/></svg>`;
  return L.divIcon({ className: "pose-marker", html: svg, iconSize: [28, 28], iconAnchor: [14, 14] });
}

function inWords(res) {
  const p = res.pose;
  const est = res.estimate;
  if (p && p.verified) {
    return ["verified", `Verified pose: the sensor is within ${p.radius_m.toFixed(1)} m and heading within ` +
      `±${p.heading_sigma_deg.toFixed(1)}° (90 % of verified test answers); registration score ` +
      `${p.score.toFixed(2)}, peak ratio ${p.peak_ratio.toFixed(2)}.`];
  }
  const retrieval = est ? ` Retrieval: ${est.note} (confidence ${est.confidence.toFixed(2)}).` : "";
  if (p) {
    return ["unverified", `Unverified pose: the best fit (score ${p.score.toFixed(2)}, peak ratio ` +
      `${p.peak_ratio.toFixed(2)}) is not clearly better than other places; treat it as a guess within ` +
      `${p.radius_m.toFixed(0)} m.${retrieval}`];
  }
  return ["unverified", `No metric pose (too little structure to register, or no raster layer).${retrieval}`];
}

function squareAround(lat, lon, halfM) {
  const dLat = halfM / 111320;
  const dLon = halfM / (111320 * Math.cos((lat * Math.PI) / 180));
  return [[lat - dLat, lon - dLon], [lat + dLat, lon + dLon]];
}

function showAnswer(name, res) {
  const group = L.layerGroup().addTo(answerLayer);
  res.matches.slice(0, TOP_K).reverse().forEach((m) => {
    const colour = RANK_COLOURS[Math.min(m.rank, RANK_COLOURS.length) - 1];
    const fit = m.registration ? `, fit ${m.registration.score.toFixed(2)}` : "";
    L.rectangle(squareAround(m.lat, m.lon, state.tileSize / 2), { color: colour, weight: 2, fillOpacity: 0.08 })
      .bindTooltip(`#${m.rank} ${m.tile_id}: distance ${m.distance.toFixed(3)}${fit}`).addTo(group);
  });
  const [stateWord, words] = inWords(res);
  const p = res.pose;
  let where = null;
  let marker = null;
  if (p) {
    where = [p.lat, p.lon];
    (res.pose_points || []).forEach(([lon, lat]) => L.circleMarker([lat, lon], {
      renderer: pointRenderer, radius: 1.5, stroke: false, fillColor: "#0b3d91", fillOpacity: 0.9,
    }).addTo(group));
    L.circle(where, { radius: p.radius_m, color: p.verified ? "#1a7f37" : "#b35c00", weight: 1.5, fillOpacity: 0.05 })
      .addTo(group);
    marker = L.marker(where, { icon: arrowIcon(p.heading_deg, p.verified), title: name }).addTo(group);
    marker.bindPopup(`<b>${name}</b><br>${words}`);
    window.agloc.poses.push({ name, lat: p.lat, lon: p.lon, heading_deg: p.heading_deg, marker });
  } else if (res.estimate) {
    const e = res.estimate;
    where = [e.lat, e.lon];
    L.circle(where, { radius: e.radius_m, color: "#b35c00", weight: 1.5, dashArray: "4 4", fillOpacity: 0.03 })
      .addTo(group);
  }
  if (where) {
    state.track.push(where);
    trackLine.setLatLngs(state.track);
  }
  const card = document.createElement("div");
  card.className = "result";
  const rows = res.matches.slice(0, TOP_K).map((m) => {
    const colour = RANK_COLOURS[Math.min(m.rank, RANK_COLOURS.length) - 1];
    const fit = m.registration ? m.registration.score.toFixed(2) : "–";
    return `<tr><td><span class="swatch" style="background:${colour}"></span> ${m.rank}</td>` +
      `<td>${m.tile_id}</td><td>${m.distance.toFixed(3)}</td><td>${fit}</td></tr>`;
  }).join("");
  const pos = p ? `E ${p.easting.toFixed(1)} N ${p.northing.toFixed(1)} (EPSG:${p.epsg}), heading ` +
    `${p.heading_deg.toFixed(1)}°` : "";
  card.innerHTML = `<b></b> <span class="state ${stateWord}">${stateWord}</span><div class="pos">${pos}</div>` +
    `<div class="words"></div><table><tr><th>rank</th><th>tile</th><th>distance</th><th>fit</th></tr>${rows}</table>`;
  card.querySelector("b").textContent = name;
  card.querySelector(".words").textContent = words;
  card.addEventListener("click", () => { if (where) map.setView(where, Math.max(map.getZoom(), 18)); });
  $("results").prepend(card);
  $("hint").hidden = true;
  if (where) map.setView(where, Math.max(map.getZoom(), 18));
  if (marker) marker.getElement().dataset.name = name;
}

// -- controls ---------------------------------------------------------------------------------------
$("file-input").addEventListener("change", (e) => {
  localizeFiles(Array.from(e.target.files));
  e.target.value = "";
});
$("api-key").value = state.key;
$("api-key").addEventListener("change", (e) => {
  state.key = e.target.value.trim();
  sessionStorage.setItem("agloc-api-key", state.key);
  $("messages").replaceChildren();
  loadStore();
});
$("clear").addEventListener("click", () => {
  answerLayer.clearLayers();
  state.track = [];
  trackLine.setLatLngs([]);
  window.agloc.poses.length = 0;
  $("results").replaceChildren();
  $("messages").replaceChildren();
  $("hint").hidden = false;
});
const mapBox = $("map");
mapBox.addEventListener("dragover", (e) => { e.preventDefault(); mapBox.classList.add("dragging"); });
mapBox.addEventListener("dragleave", () => mapBox.classList.remove("dragging"));
mapBox.addEventListener("drop", (e) => {
  e.preventDefault();
  mapBox.classList.remove("dragging");
  localizeFiles(Array.from(e.dataTransfer.files));
});

window.agloc = { map, poses: [], tilesLoaded: false };  // for the browser test and the console
loadStore();
