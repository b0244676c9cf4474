// companiond's shore page: MQTT 5 over WebSockets (mqtt.js), a map of our own on a canvas
// in the boats' local frame (north up, metres), uPlot for the cross-track error.
// Payloads: docs/interfaces.md (telemetry, state, cmd/result). Every buffer is bounded,
// so an hour at 10 Hz from several boats holds the same memory as a minute.
"use strict";
(() => {
  const RAD = Math.PI / 180;
  const TRACK_CAP = 36000; // 1 h at 10 Hz per boat
  const XTE_CAP = 3000; // 5 min at 10 Hz per boat
  const XTE_WINDOW_S = 300;
  const RESULTS_KEPT = 20;
  const TILE_CACHE = 192;
  const COMMAND_TIMEOUT_MS = 30000;
  const COLORS = ["#1f5fbf", "#c0392b", "#1e8449", "#b9770e", "#7d3c98", "#117a8b"];
  const AUTH_CODES = new Set([4, 5, 134, 135]);

  // --- the local frame: companiond/geo.py's Origin (WGS84 → ECEF → local NED) -----------
  const WGS_A = 6378137.0;
  const WGS_F = 1 / 298.257223563;
  const WGS_E2 = WGS_F * (2 - WGS_F);
  function ecef(latDeg, lonDeg) {
    const lat = latDeg * RAD;
    const lon = lonDeg * RAD;
    const s = Math.sin(lat);
    const n = WGS_A / Math.sqrt(1 - WGS_E2 * s * s);
    return [n * Math.cos(lat) * Math.cos(lon), n * Math.cos(lat) * Math.sin(lon), n * (1 - WGS_E2) * s];
  }
  class Frame {
    constructor(lat, lon) {
      this.lat = lat;
      this.lon = lon;
      this.o = ecef(lat, lon);
      this.sl = Math.sin(lat * RAD);
      this.cl = Math.cos(lat * RAD);
      this.so = Math.sin(lon * RAD);
      this.co = Math.cos(lon * RAD);
      // Metres per degree, for the inverse (tile selection only: a metre off is nothing).
      this.mLat = 111132.954 - 559.822 * Math.cos(2 * lat * RAD);
      this.mLon = 111412.84 * Math.cos(lat * RAD);
    }
    toNE(lat, lon) {
      const p = ecef(lat, lon);
      const dx = p[0] - this.o[0];
      const dy = p[1] - this.o[1];
      const dz = p[2] - this.o[2];
      const e = -this.so * dx + this.co * dy;
      const n = -this.sl * this.co * dx - this.sl * this.so * dy + this.cl * dz;
      return [n, e];
    }
    toLatLon(n, e) {
      return [this.lat + n / this.mLat, this.lon + e / this.mLon];
    }
  }

  // --- a fixed-size ring of numeric columns --------------------------------------------
  class Ring {
    constructor(cap, ncols) {
      this.cap = cap;
      this.n = 0;
      this.head = 0; // next write
      this.cols = [];
      for (let i = 0; i < ncols; i++) this.cols.push(new Float64Array(cap));
    }
    push(...vals) {
      for (let i = 0; i < vals.length; i++) this.cols[i][this.head] = vals[i];
      this.head = (this.head + 1) % this.cap;
      if (this.n < this.cap) this.n++;
    }
    idx(i) { // i-th oldest
      return (this.head - this.n + i + this.cap) % this.cap;
    }
    last(col) {
      return this.n ? this.cols[col][(this.head - 1 + this.cap) % this.cap] : NaN;
    }
  }

  // --- page state ----------------------------------------------------------------------
  const $ = (id) => document.getElementById(id);
  const pageId = Math.random().toString(36).slice(2, 10);
  const page = {
    root: "companiond",
    client: null,
    account: "",
    connected: false,
    boats: new Map(),
    frame: null,
    water: [], // polygons: arrays of rings of [n, e]
    routes: [], // {name, waypoints: [{lat, lon}], plan?}
    assignments: new Map(), // survey → payload
    raster: null, // {pm, header, tiles: Map}
    forcemap: null, // forcemap.json of `companiond dashboard --forcemap`
    view: { cn: 0, ce: 0, s: 2, follow: true },
    dirty: true,
    seq: 0,
    stats: { messages: 0, frames: 0, drawMsTotal: 0, drawMsMax: 0 }, // how smooth it keeps
  };
  window.dashboard = page; // for the browser tests and for a curious operator's console

  function setText(el, text) {
    if (el.textContent !== text) el.textContent = text;
  }
  function fmt(x, digits = 1, unit = "") {
    return typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) + unit : "–";
  }
  function ensureFrame(lat, lon) {
    if (!page.frame && Number.isFinite(lat) && Number.isFinite(lon)) page.frame = new Frame(lat, lon);
    return page.frame;
  }

  // --- boats ---------------------------------------------------------------------------
  function boat(vid) {
    let b = page.boats.get(vid);
    if (b) return b;
    const el = $("boat-template").content.firstElementChild.cloneNode(true);
    const color = COLORS[page.boats.size % COLORS.length];
    el.style.setProperty("--c", color);
    el.dataset.vid = vid;
    b = {
      vid, color, el,
      q: (sel) => el.querySelector(sel),
      telem: null, state: null, status: "",
      lastMsg: 0, // performance.now() of the last telemetry
      track: new Ring(TRACK_CAP, 5), // t, n, e, surveying (0/1), lat
      trackLon: new Float64Array(TRACK_CAP),
      xte: new Ring(XTE_CAP, 2), // t, xte_m
      xteView: [new Float64Array(XTE_CAP), new Float64Array(XTE_CAP)],
      results: [],
      allowed: null, // null: not known yet; the first ping's PUBACK tells
      plot: null,
      route: null, // the waypoints this page or the fleet gave it
    };
    page.boats.set(vid, b);
    el.querySelectorAll("button.cmd").forEach((btn) =>
      btn.addEventListener("click", () => send(b, { command: btn.dataset.cmd, ...forceOf(b, btn.dataset.cmd) })));
    b.q(".start").addEventListener("click", () => startMission(b));
    b.q(".setmode").addEventListener("click", () => send(b, { command: "control.mode", mode: b.q(".ctlmode").value }));
    setText(b.q(".vid"), vid);
    fillRoutes(b);
    const boats = $("boats");
    const sorted = [...page.boats.keys()].sort();
    const before = sorted[sorted.indexOf(vid) + 1];
    boats.insertBefore(el, before ? page.boats.get(before).el : null);
    b.plot = new uPlot(
      {
        width: 420, height: 110,
        scales: { x: { time: true } },
        series: [{}, { label: "xte m", stroke: color, width: 1.5 }],
        axes: [{ size: 28 }, { size: 40 }],
        legend: { show: false },
        cursor: { show: false },
      },
      [[], []],
      b.q(".plot"),
    );
    if (page.connected) probe(b);
    return b;
  }

  function forceOf(b, command) {
    return command === "hold" && b.q(".force").checked ? { force: true } : {};
  }

  function onTelemetry(b, t) {
    b.telem = t;
    b.lastMsg = performance.now();
    if (Number.isFinite(t.lat) && Number.isFinite(t.lon)) {
      const f = ensureFrame(t.lat, t.lon);
      const [n, e] = f.toNE(t.lat, t.lon);
      const surveying = t.mission_state === "running" ? 1 : 0;
      const tr = b.track;
      // A point only when the boat moved or a second passed: a moored boat fills nothing.
      const ln = tr.last(1), le = tr.last(2), lt = tr.last(0);
      if (!tr.n || Math.hypot(n - ln, e - le) > 0.05 || t.t - lt > 1 || tr.last(3) !== surveying) {
        b.trackLon[tr.head] = t.lon;
        tr.push(t.t, n, e, surveying, t.lat);
      }
    }
    if (typeof t.xte_m === "number" && Number.isFinite(t.xte_m)) b.xte.push(t.t, t.xte_m);
    page.dirty = true;
  }

  function onState(b, s) {
    // The mode picker starts at the mode asked for, not at the list's first entry.
    if (!b.state && s.control && s.control.requested) b.q(".ctlmode").value = s.control.requested;
    b.state = s;
    page.dirty = true;
  }

  function onSoundings(b, s) {
    // The boat's own live coverage (survey/live.py): the sonar's word on what was swept,
    // beside the page's estimate from the telemetry track.
    if (s && typeof s === "object" && !Array.isArray(s)) b.sonar = s;
    page.dirty = true;
  }

  function sonarText(so) {
    if (!so) return "–";
    const parts = [`${so.soundings ?? 0} soundings (${so.accepted ?? 0} kept)`];
    if (so.depth_m != null) parts.push(`depth ${fmt(so.depth_m, 2)} m (${fmt(so.min_depth_m, 2)}–${fmt(so.max_depth_m, 2)})`);
    if (so.covered != null) parts.push(`swept ${fmt(100 * so.covered, 1)} % of the corridor`);
    parts.push(`${so.holidays_behind ?? 0} holidays behind, ${fmt(so.holidays_m2 ?? 0, 0)} m²`);
    if (so.refly) parts.push(so.refly_waypoints != null ? `re-fly ${so.refly_waypoints} waypoints` : "re-fly at the end");
    return parts.join("; ");
  }

  // --- commands and their results (MQTT 5 response topic per page) ---------------------
  function responseTopic(vid) {
    return `${page.root}/${vid}/cmd/result/${page.account || "anonymous"}/${pageId}`;
  }
  function commandTopic(vid) {
    // cmd/by/<account>: the broker's ACL makes the sender name its own (docs/interfaces.md).
    return /^[^/#+]+$/.test(page.account) ? `${page.root}/${vid}/cmd/by/${page.account}` : `${page.root}/${vid}/cmd`;
  }

  function send(b, body, { quiet = false } = {}) {
    const id = `dash-${pageId}-${++page.seq}`;
    const entry = { id, command: body.command, t0: performance.now(), status: "sent", text: "", quiet };
    b.results.unshift(entry);
    b.results.length = Math.min(b.results.length, RESULTS_KEPT);
    entry.timer = setTimeout(() => {
      if (entry.status === "sent" || entry.status === "acked") {
        entry.status = "fail";
        entry.text = "no answer within 30 s";
        renderResults(b);
      }
    }, COMMAND_TIMEOUT_MS);
    renderResults(b);
    page.client.publish(
      commandTopic(b.vid),
      JSON.stringify({ id, ...body }),
      { qos: 1, properties: { responseTopic: responseTopic(b.vid) } },
      (err) => {
        if (err) {
          // MQTT 5 PUBACK with a reason code: the broker refused (ACL).
          entry.status = "fail";
          entry.text = `refused by the broker: ${err.message || err}`;
          if (err.code === 135 || /authori/i.test(String(err.message))) setAllowed(b, false);
          clearTimeout(entry.timer);
        } else {
          if (entry.status === "sent") entry.status = "acked";
          setAllowed(b, true);
        }
        renderResults(b);
      },
    );
    return id;
  }

  function onResult(b, r) {
    const entry = b.results.find((x) => x.id === r.id);
    if (!entry) return;
    clearTimeout(entry.timer);
    const ms = Math.round(performance.now() - entry.t0);
    entry.status = r.ok ? "ok" : "fail";
    if (r.ok) {
      const notes = Array.isArray(r.notes) && r.notes.length ? ` (${r.notes.length} note(s))` : "";
      entry.text = `ok, ${ms} ms${notes}`;
      if (entry.onOk) entry.onOk(r);
    } else {
      const e = r.error || {};
      entry.text = `${e.code || "error"}: ${e.message || ""} (${ms} ms)`;
    }
    renderResults(b);
  }

  function setAllowed(b, ok) {
    if (b.allowed === ok) return;
    b.allowed = ok;
    b.q(".controls").hidden = !ok;
    b.el.dataset.allowed = String(ok);
  }

  function probe(b) {
    // A ping through the same path as every command: its PUBACK says whether this account
    // may command the boat (MQTT 5 reason codes), its result that the daemon hears it.
    if (b.probed) return;
    b.probed = true;
    send(b, { command: "ping" }, { quiet: true });
  }

  function renderResults(b) {
    const ol = b.q(".results");
    const items = b.results.filter((x) => !x.quiet || x.status === "fail");
    ol.replaceChildren(
      ...items.map((x) => {
        const li = document.createElement("li");
        li.className = x.status === "ok" ? "ok" : x.status === "fail" ? "fail" : "wait";
        li.dataset.command = x.command;
        li.dataset.status = x.status;
        li.textContent = `${x.command} → ${x.status === "sent" || x.status === "acked" ? "waiting…" : x.text}`;
        return li;
      }),
    );
  }

  function startMission(b) {
    const sel = b.q(".route");
    const r = page.routes[Number(sel.value)];
    if (!r) {
      const entry = { id: "-", command: "mission.start", status: "fail", text: "load a .plan or GeoJSON route first (drop it on the page)" };
      b.results.unshift(entry);
      renderResults(b);
      return;
    }
    const mission = r.plan ? { plan: r.plan } : { waypoints: r.waypoints };
    const speed = parseFloat(b.q(".speed").value);
    if (Number.isFinite(speed)) mission.speed_m_s = speed;
    const body = { command: "mission.start", mission };
    if (b.q(".force").checked) body.force = true;
    send(b, body);
    const entry = b.results[0];
    entry.onOk = () => { b.route = r.waypoints; page.dirty = true; };
  }

  function fillRoutes(b) {
    const sel = b.q(".route");
    const keep = sel.value;
    sel.replaceChildren(
      ...page.routes.map((r, i) => {
        const o = document.createElement("option");
        o.value = String(i);
        o.textContent = r.name;
        return o;
      }),
    );
    if (keep && Number(keep) < page.routes.length) sel.value = keep;
    else if (page.routes.length) {
      // Boat k takes route k when a file holds one route per boat.
      const k = [...page.boats.keys()].sort().indexOf(b.vid);
      sel.value = String(Math.max(0, Math.min(k, page.routes.length - 1)));
    }
  }

  // --- files: .plan, GeoJSON (water polygons, routes), mission JSON, PMTiles ----------
  function planWaypoints(plan) {
    const out = [];
    const walk = (items) => {
      for (const it of items || []) {
        if (it.type === "ComplexItem") {
          walk((it.TransectStyleComplexItem || {}).Items);
          continue;
        }
        if (![16, 17, 18, 19, 31, 82].includes(it.command)) continue;
        const p = it.params || [];
        let lat = p[4], lon = p[5];
        if (!Number.isFinite(lat) && Array.isArray(it.coordinate)) [lat, lon] = it.coordinate;
        if (Number.isFinite(lat) && Number.isFinite(lon)) out.push({ lat, lon });
      }
    };
    walk((plan.mission || {}).items);
    return out;
  }

  function readGeoJSON(obj, name) {
    const feats = obj.type === "FeatureCollection" ? obj.features : obj.type === "Feature" ? [obj] : [{ geometry: obj, properties: {} }];
    let polys = 0, lines = 0;
    feats.forEach((f, i) => {
      const g = f.geometry || {};
      const props = f.properties || {};
      const polygons = g.type === "Polygon" ? [g.coordinates] : g.type === "MultiPolygon" ? g.coordinates : [];
      for (const rings of polygons) {
        const [lon0, lat0] = rings[0][0];
        const fr = ensureFrame(lat0, lon0);
        page.water.push(rings.map((ring) => ring.map(([lon, lat]) => fr.toNE(lat, lon))));
        polys++;
      }
      const ls = g.type === "LineString" ? [g.coordinates] : g.type === "MultiLineString" ? g.coordinates : [];
      for (const coords of ls) {
        const wps = coords.map(([lon, lat]) => ({ lat, lon }));
        if (wps.length < 2) continue;
        ensureFrame(wps[0].lat, wps[0].lon);
        const label = props.boat !== undefined ? `boat ${props.boat}` : `${i + 1}`;
        page.routes.push({ name: `${name} ${label}`, waypoints: wps });
        lines++;
      }
    });
    if (!polys && !lines) throw new Error("no Polygon (water) or LineString (route) in it");
    return `${polys} water polygon(s), ${lines} route(s)`;
  }

  async function loadFile(file) {
    if (/\.pmtiles$/i.test(file.name)) return loadRaster(file);
    const text = await file.text();
    let obj;
    try {
      obj = JSON.parse(text);
    } catch (e) {
      throw new Error(`not JSON (${e.message})`);
    }
    if (obj && (obj.fileType === "Plan" || obj.mission)) {
      const wps = planWaypoints(obj);
      if (wps.length < 1) throw new Error("a .plan with no waypoints");
      ensureFrame(wps[0].lat, wps[0].lon);
      page.routes.push({ name: file.name, waypoints: wps, plan: obj });
      return `${wps.length} waypoints`;
    }
    if (obj && Array.isArray(obj.waypoints)) {
      ensureFrame(obj.waypoints[0].lat, obj.waypoints[0].lon);
      page.routes.push({ name: file.name, waypoints: obj.waypoints });
      return `${obj.waypoints.length} waypoints`;
    }
    if (obj && typeof obj.type === "string") return readGeoJSON(obj, file.name);
    throw new Error("neither a QGroundControl .plan, a mission JSON nor GeoJSON");
  }

  async function loadFiles(files) {
    const said = [];
    for (const f of files) {
      try {
        said.push(`${f.name}: ${await loadFile(f)}`);
      } catch (e) {
        said.push(`${f.name}: refused, ${e.message}`);
      }
    }
    setText($("loaded"), said.join("; "));
    for (const b of page.boats.values()) fillRoutes(b);
    page.view.follow = true;
    page.dirty = true;
  }

  async function loadRaster(file) {
    const pm = new pmtiles.PMTiles(new pmtiles.FileSource(file));
    const header = await pm.getHeader();
    // Raster tile types: 2 png, 3 jpeg, 4 webp, 5 avif.
    if (![2, 3, 4, 5].includes(header.tileType)) throw new Error("not a raster PMTiles (vector tiles are not drawn)");
    page.raster = { pm, header, tiles: new Map() };
    ensureFrame((header.minLat + header.maxLat) / 2, (header.minLon + header.maxLon) / 2);
    return `raster z${header.minZoom}-${header.maxZoom}`;
  }

  function tile(z, x, y) {
    const r = page.raster;
    const key = `${z}/${x}/${y}`;
    let t = r.tiles.get(key);
    if (t) {
      r.tiles.delete(key); // least recently used last
      r.tiles.set(key, t);
      return t;
    }
    t = { img: null };
    r.tiles.set(key, t);
    if (r.tiles.size > TILE_CACHE) {
      const [oldKey, old] = r.tiles.entries().next().value;
      if (old.img && old.img.close) old.img.close();
      r.tiles.delete(oldKey);
    }
    r.pm.getZxy(z, x, y).then(async (res) => {
      if (!res) return;
      t.img = await createImageBitmap(new Blob([res.data]));
      page.dirty = true;
    }).catch(() => {});
    return t;
  }

  // --- the map -------------------------------------------------------------------------
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const toX = (e) => (e - page.view.ce) * page.view.s + canvas.width / 2;
  const toY = (n) => canvas.height / 2 - (n - page.view.cn) * page.view.s;

  function fit() {
    let nMin = Infinity, nMax = -Infinity, eMin = Infinity, eMax = -Infinity;
    const add = (n, e) => {
      if (n < nMin) nMin = n; if (n > nMax) nMax = n;
      if (e < eMin) eMin = e; if (e > eMax) eMax = e;
    };
    for (const poly of page.water) for (const [n, e] of poly[0]) add(n, e);
    if (page.frame) for (const r of page.routes) for (const w of r.waypoints) add(...page.frame.toNE(w.lat, w.lon));
    if (page.frame && page.forcemap && $("fmfield").value !== "off") {
      const pts = page.forcemap.points;
      for (let i = 0; i < pts.length; i += 7) add(...page.frame.toNE(pts[i].lat, pts[i].lon));
    }
    for (const b of page.boats.values()) {
      const tr = b.track;
      for (let i = 0; i < tr.n; i += 10) { const k = tr.idx(i); add(tr.cols[1][k], tr.cols[2][k]); }
      if (tr.n) add(tr.last(1), tr.last(2));
    }
    if (!Number.isFinite(nMin)) return;
    const pad = 60; // the tool bar, the legend and the boats' labels sit in it
    page.view.cn = (nMin + nMax) / 2;
    page.view.ce = (eMin + eMax) / 2;
    page.view.s = Math.min(
      (canvas.width - 2 * pad) / Math.max(eMax - eMin, 40),
      (canvas.height - 2 * pad) / Math.max(nMax - nMin, 40),
    );
  }

  function drawRaster() {
    const r = page.raster;
    if (!r || !page.frame) return;
    const { header } = r;
    const fr = page.frame;
    const mpp = 1 / page.view.s;
    let z = Math.round(Math.log2((156543.03 * Math.cos(fr.lat * RAD)) / mpp));
    z = Math.max(header.minZoom, Math.min(header.maxZoom, z));
    const W = canvas.width, H = canvas.height;
    const [latTop, lonLeft] = fr.toLatLon(page.view.cn + H / 2 / page.view.s, page.view.ce - W / 2 / page.view.s);
    const [latBot, lonRight] = fr.toLatLon(page.view.cn - H / 2 / page.view.s, page.view.ce + W / 2 / page.view.s);
    const nT = 2 ** z;
    const tx = (lon) => Math.floor(((lon + 180) / 360) * nT);
    const ty = (lat) => Math.floor(((1 - Math.log(Math.tan(lat * RAD) + 1 / Math.cos(lat * RAD)) / Math.PI) / 2) * nT);
    const lonOf = (x) => (x / nT) * 360 - 180;
    const latOf = (y) => Math.atan(Math.sinh(Math.PI * (1 - (2 * y) / nT))) / RAD;
    const x0 = tx(lonLeft), x1 = tx(lonRight), y0 = ty(latTop), y1 = ty(latBot);
    if ((x1 - x0 + 1) * (y1 - y0 + 1) > 64) return; // zoomed out past the file: draw none
    for (let x = x0; x <= x1; x++) {
      for (let y = y0; y <= y1; y++) {
        const t = tile(z, x, y);
        if (!t.img) continue;
        const [n0, e0] = fr.toNE(latOf(y), lonOf(x));
        const [n1, e1] = fr.toNE(latOf(y + 1), lonOf(x + 1));
        ctx.drawImage(t.img, toX(e0), toY(n0), toX(e1) - toX(e0), toY(n1) - toY(n0));
      }
    }
  }

  function ringPath(ring, c = ctx, X = toX, Y = toY) {
    ring.forEach(([n, e], i) => (i ? c.lineTo(X(e), Y(n)) : c.moveTo(X(e), Y(n))));
    c.closePath();
  }

  function trackPath(b, onlySurveying, c = ctx, X = toX, Y = toY) {
    const tr = b.track;
    const [T, N, E, S] = tr.cols;
    c.beginPath();
    let pen = false, lastT = 0, px = 0, py = 0;
    const last = tr.n - 1;
    for (let i = 0; i < tr.n; i++) {
      const k = tr.idx(i);
      const ok = !onlySurveying || S[k] === 1;
      if (!ok || T[k] - lastT > 5) pen = false; // a gap in telemetry is not a line
      lastT = T[k];
      if (!ok) continue;
      const x = X(E[k]), y = Y(N[k]);
      if (pen) {
        // Under a pixel from the last vertex drawn adds nothing but time: an hour's track
        // zoomed out is a few thousand vertices, not 36 000.
        if (Math.abs(x - px) + Math.abs(y - py) < 1 && i !== last) continue;
        c.lineTo(x, y);
      } else {
        c.moveTo(x, y);
      }
      px = x;
      py = y;
      pen = true;
    }
  }

  function arrow(x, y, dx, dy, sigmaPx, color, label) {
    ctx.strokeStyle = color;
    ctx.fillStyle = color;
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x, y);
    ctx.lineTo(x + dx, y + dy);
    ctx.stroke();
    const a = Math.atan2(dy, dx);
    ctx.beginPath();
    ctx.moveTo(x + dx, y + dy);
    ctx.lineTo(x + dx - 7 * Math.cos(a - 0.4), y + dy - 7 * Math.sin(a - 0.4));
    ctx.lineTo(x + dx - 7 * Math.cos(a + 0.4), y + dy - 7 * Math.sin(a + 0.4));
    ctx.fill();
    if (sigmaPx > 0.5) {
      ctx.globalAlpha = 0.5;
      ctx.setLineDash([3, 3]);
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.arc(x + dx, y + dy, sigmaPx, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.globalAlpha = 1;
    }
    ctx.font = "11px system-ui";
    ctx.fillText(label, x + dx + 4, y + dy - 4);
  }

  // --- holidays: the water no swath has covered yet -----------------------------------
  // A mask in the local frame (at most 600 px a side): the water, less every boat's swept
  // band. Its pixels left are the holidays; drawn over the map in orange and counted. A
  // shore-side figure of what the telemetry track swept (the survey's own coverage topic,
  // when the boats publish one, is the sonar's word).
  const mask = document.createElement("canvas");
  const maskCtx = mask.getContext("2d", { willReadFrequently: true });
  page.coverage = null;
  let coverageDue = 0;
  const stripes = (() => {
    const t = document.createElement("canvas");
    t.width = t.height = 4;
    const c = t.getContext("2d");
    c.strokeStyle = "#e8590c";
    c.lineWidth = 1;
    c.beginPath();
    c.moveTo(0, 4); c.lineTo(4, 0);
    c.stroke();
    return maskCtx.createPattern(t, "repeat");
  })();

  function updateCoverage() {
    const swath = parseFloat($("swath").value) || 0;
    if (!page.water.length || swath <= 0) {
      page.coverage = null;
      return;
    }
    let nMin = Infinity, nMax = -Infinity, eMin = Infinity, eMax = -Infinity;
    for (const poly of page.water) for (const [n, e] of poly[0]) {
      nMin = Math.min(nMin, n); nMax = Math.max(nMax, n); eMin = Math.min(eMin, e); eMax = Math.max(eMax, e);
    }
    const res = Math.max((nMax - nMin) / 600, (eMax - eMin) / 600, 0.25); // metres a pixel
    const w = Math.ceil((eMax - eMin) / res) + 2, h = Math.ceil((nMax - nMin) / res) + 2;
    if (mask.width !== w || mask.height !== h) { mask.width = w; mask.height = h; }
    const X = (e) => (e - eMin) / res + 1, Y = (n) => (nMax - n) / res + 1;
    maskCtx.globalCompositeOperation = "source-over";
    maskCtx.clearRect(0, 0, w, h);
    maskCtx.beginPath();
    for (const poly of page.water) for (const ring of poly) ringPath(ring, maskCtx, X, Y);
    maskCtx.fillStyle = "#ff7f0e";
    maskCtx.fill("evenodd");
    const water = countOpaque();
    maskCtx.globalCompositeOperation = "destination-out";
    maskCtx.lineWidth = swath / res;
    maskCtx.lineCap = "round";
    maskCtx.lineJoin = "round";
    for (const b of page.boats.values()) {
      trackPath(b, true, maskCtx, X, Y);
      maskCtx.stroke();
    }
    const left = countOpaque();
    // Drawn as orange stripes, so the water's blue stays readable between them.
    maskCtx.globalCompositeOperation = "source-in";
    maskCtx.fillStyle = stripes;
    maskCtx.setTransform(1 / res, 0, 0, 1 / res, 0, 0); // stripes a fixed width in metres
    maskCtx.fillRect(0, 0, w * res, h * res);
    maskCtx.setTransform(1, 0, 0, 1, 0, 0);
    page.coverage = {
      water_m2: water * res * res, holidays_m2: left * res * res,
      swept_fraction: water ? 1 - left / water : 0, bbox: [nMin, nMax, eMin, eMax], res,
    };
  }

  function countOpaque() {
    const d = maskCtx.getImageData(0, 0, mask.width, mask.height).data;
    let k = 0;
    for (let i = 3; i < d.length; i += 4) if (d[i] > 127) k++;
    return k;
  }

  // The force map (companiond dashboard --forcemap): one arrow a grid cell, where the field
  // moves to, scaled to the cell; faint where the map is unsure (std towards 0.3 m/s).
  function drawForceMap() {
    const fm = page.forcemap;
    const which = $("fmfield").value;
    if (!fm || !page.frame || which === "off") return;
    const cellPx = fm.cell_m * page.view.s;
    if (cellPx < 6) return; // zoomed out past reading: none rather than a smear
    let vmax = 0;
    for (const p of fm.points) if (p[which]) vmax = Math.max(vmax, Math.hypot(p[which].n, p[which].e));
    if (vmax <= 0) return;
    const k = (0.8 * cellPx) / vmax;
    ctx.strokeStyle = which === "current" ? "#0e6655" : "#6c3483";
    ctx.lineWidth = 1.2;
    for (const p of fm.points) {
      const f = p[which];
      if (!f) continue;
      const [n, e] = page.frame.toNE(p.lat, p.lon);
      const x = toX(e) - (f.e * k) / 2, y = toY(n) + (f.n * k) / 2;
      const dx = f.e * k, dy = -f.n * k;
      ctx.globalAlpha = Math.max(0.15, Math.min(1, 1 - f.std / 0.3));
      ctx.beginPath();
      ctx.moveTo(x, y);
      ctx.lineTo(x + dx, y + dy);
      const a = Math.atan2(dy, dx);
      ctx.lineTo(x + dx - 4 * Math.cos(a - 0.5), y + dy - 4 * Math.sin(a - 0.5));
      ctx.moveTo(x + dx, y + dy);
      ctx.lineTo(x + dx - 4 * Math.cos(a + 0.5), y + dy - 4 * Math.sin(a + 0.5));
      ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }

  function drawMap() {
    const W = canvas.clientWidth, H = canvas.clientHeight;
    if (canvas.width !== W || canvas.height !== H) {
      canvas.width = W;
      canvas.height = H;
    }
    if (page.view.follow) fit();
    ctx.fillStyle = page.water.length ? "#e6dfc8" : "#d7e4ef";
    ctx.fillRect(0, 0, W, H);
    drawRaster();
    // Water: the outer ring is the shore, the inner rings the islands (even-odd fill).
    for (const poly of page.water) {
      ctx.beginPath();
      for (const ring of poly) ringPath(ring);
      ctx.fillStyle = page.raster ? "rgba(120,180,230,0.35)" : "#b9d7ef";
      ctx.fill("evenodd");
      ctx.strokeStyle = "#6d8aa6";
      ctx.lineWidth = 1;
      ctx.stroke();
    }
    const fr = page.frame;
    drawForceMap();
    // The swept footprint: the track while surveying, as wide as the swath.
    const swath = parseFloat($("swath").value) || 0;
    for (const b of page.boats.values()) {
      if (swath <= 0) break;
      trackPath(b, true);
      ctx.strokeStyle = b.color;
      ctx.globalAlpha = 0.18;
      ctx.lineWidth = Math.max(1, swath * page.view.s);
      ctx.lineCap = "round";
      ctx.lineJoin = "round";
      ctx.stroke();
      ctx.globalAlpha = 1;
    }
    if (performance.now() > coverageDue) {
      coverageDue = performance.now() + 2000;
      updateCoverage();
    }
    const cov = page.coverage;
    if (cov && $("holidays").checked) {
      const [, nMax, eMin] = cov.bbox;
      ctx.globalAlpha = 0.7;
      ctx.drawImage(mask, toX(eMin - cov.res), toY(nMax + cov.res), mask.width * cov.res * page.view.s, mask.height * cov.res * page.view.s);
      ctx.globalAlpha = 1;
    }
    // The holidays each boat's sonar reports behind it: a ring as large as the holiday.
    if (fr && $("holidays").checked) {
      for (const b of page.boats.values()) {
        const hs = b.sonar && Array.isArray(b.sonar.holidays) ? b.sonar.holidays : [];
        for (const hd of hs) {
          if (!Number.isFinite(hd.lat) || !Number.isFinite(hd.lon)) continue;
          const [hn, he] = fr.toNE(hd.lat, hd.lon);
          const r = Math.max(4, Math.sqrt(Math.max(0, hd.area_m2 || 0) / Math.PI) * page.view.s);
          ctx.strokeStyle = "#e8590c";
          ctx.lineWidth = 2;
          ctx.beginPath();
          ctx.arc(toX(he), toY(hn), r, 0, 2 * Math.PI);
          ctx.stroke();
        }
      }
    }
    if (cov) {
      setText($("coverage"), `swept ${(100 * cov.swept_fraction).toFixed(1)} % of the water; holidays ${Math.round(cov.holidays_m2)} m²`);
    } else {
      setText($("coverage"), "");
    }
    // Lanes: every loaded route, and each boat's own.
    ctx.setLineDash([6, 4]);
    ctx.lineWidth = 1;
    ctx.strokeStyle = "#4a5868";
    if (fr) {
      const drawRoute = (wps) => {
        ctx.beginPath();
        wps.forEach((w, i) => { const [n, e] = fr.toNE(w.lat, w.lon); i ? ctx.lineTo(toX(e), toY(n)) : ctx.moveTo(toX(e), toY(n)); });
        ctx.stroke();
      };
      for (const r of page.routes) drawRoute(r.waypoints);
      for (const b of page.boats.values()) {
        ctx.strokeStyle = b.color;
        // The fleet's pieces: the ones left dashed in the boat's colour, the done ones faint.
        for (const p of (b.fleet && b.fleet.pieces) || []) {
          if (p.wps.length < 2) continue;
          ctx.globalAlpha = p.state === "done" || p.state === "moved" ? 0.3 : 1;
          drawRoute(p.wps);
        }
        ctx.globalAlpha = 1;
        if (b.route) drawRoute(b.route);
      }
    }
    ctx.setLineDash([]);
    for (const b of page.boats.values()) {
      trackPath(b, false);
      ctx.strokeStyle = b.color;
      ctx.lineWidth = 1.5;
      ctx.stroke();
      const t = b.telem;
      if (!t || !b.track.n || !fr) continue;
      const x = toX(b.track.last(2)), y = toY(b.track.last(1));
      if (t.setpoint && Number.isFinite(t.setpoint.lat)) {
        const [sn, se] = fr.toNE(t.setpoint.lat, t.setpoint.lon);
        const sx = toX(se), sy = toY(sn);
        ctx.strokeStyle = b.color;
        ctx.setLineDash([2, 3]);
        ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(sx, sy); ctx.stroke();
        ctx.setLineDash([]);
        ctx.lineWidth = 2;
        ctx.beginPath(); ctx.moveTo(sx - 5, sy - 5); ctx.lineTo(sx + 5, sy + 5); ctx.moveTo(sx + 5, sy - 5); ctx.lineTo(sx - 5, sy + 5); ctx.stroke();
      }
      const h = (t.heading_deg ?? t.cog_deg ?? 0) * RAD;
      ctx.save();
      ctx.translate(x, y);
      ctx.rotate(h);
      ctx.beginPath();
      ctx.moveTo(0, -12); ctx.lineTo(6, 8); ctx.lineTo(0, 4); ctx.lineTo(-6, 8); ctx.closePath();
      ctx.fillStyle = b.color;
      ctx.fill();
      ctx.strokeStyle = "#fff";
      ctx.lineWidth = 1;
      ctx.stroke();
      ctx.restore();
      ctx.fillStyle = "#1d2633";
      ctx.font = "bold 12px system-ui";
      ctx.fillText(b.vid, x + 10, y + 14);
      // Wind blows toward from+180; current flows to to_deg. Pixels per m/s, not metres:
      // the arrows stay readable at any zoom. The dashed circle is the 1σ of the tip.
      if (t.wind) {
        const to = (t.wind.from_deg + 180) * RAD;
        const k = 8;
        arrow(x, y, Math.sin(to) * t.wind.speed_m_s * k, -Math.cos(to) * t.wind.speed_m_s * k,
          (t.wind.sigma_m_s || 0) * k, "#6c3483", `wind ${fmt(t.wind.speed_m_s)} m/s`);
      }
      if (t.current) {
        const to = t.current.to_deg * RAD;
        const k = 80;
        arrow(x, y, Math.sin(to) * t.current.speed_m_s * k, -Math.cos(to) * t.current.speed_m_s * k,
          (t.current.sigma_m_s || 0) * k, "#0e6655", `current ${fmt(t.current.speed_m_s, 2)} m/s`);
      }
    }
    // Scale bar and the frame's origin.
    const target = 120 / page.view.s;
    const p10 = 10 ** Math.floor(Math.log10(target));
    const len = [1, 2, 5, 10].map((m) => m * p10).filter((m) => m <= target).pop() || p10;
    ctx.fillStyle = "#1d2633";
    ctx.fillRect(12, H - 40, len * page.view.s, 3);
    ctx.font = "11px system-ui";
    ctx.fillText(`${len} m`, 12, H - 44);
    setText($("scale"), fr ? `north up; origin ${fr.lat.toFixed(5)}, ${fr.lon.toFixed(5)}` : "waiting for a position or a plan");
  }

  let drawing = false;
  setInterval(() => {
    if (!page.dirty || drawing || document.hidden) return;
    drawing = true;
    requestAnimationFrame(() => {
      page.dirty = false;
      const t0 = performance.now();
      try {
        drawMap();
      } finally {
        drawing = false;
        const ms = performance.now() - t0;
        const st = page.stats;
        st.frames++;
        st.drawMsTotal += ms;
        if (ms > st.drawMsMax) st.drawMsMax = ms;
      }
    });
  }, 100);

  let drag = null;
  canvas.addEventListener("pointerdown", (ev) => { drag = { x: ev.clientX, y: ev.clientY }; canvas.setPointerCapture(ev.pointerId); });
  canvas.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    page.view.follow = false;
    page.view.ce -= (ev.clientX - drag.x) / page.view.s;
    page.view.cn += (ev.clientY - drag.y) / page.view.s;
    drag = { x: ev.clientX, y: ev.clientY };
    page.dirty = true;
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    page.view.follow = false;
    const k = Math.exp(-ev.deltaY * 0.0015);
    const r = canvas.getBoundingClientRect();
    const mx = ev.clientX - r.left, my = ev.clientY - r.top;
    const e = page.view.ce + (mx - canvas.width / 2) / page.view.s;
    const n = page.view.cn - (my - canvas.height / 2) / page.view.s;
    page.view.s *= k;
    page.view.ce = e - (mx - canvas.width / 2) / page.view.s;
    page.view.cn = n + (my - canvas.height / 2) / page.view.s;
    page.dirty = true;
  }, { passive: false });
  $("fit").addEventListener("click", () => { page.view.follow = true; page.dirty = true; });
  $("swath").addEventListener("input", () => { coverageDue = 0; page.dirty = true; });
  $("holidays").addEventListener("change", () => { page.dirty = true; });
  $("fmfield").addEventListener("change", () => { page.dirty = true; });

  // --- panels --------------------------------------------------------------------------
  function percentAlong(b) {
    const t = b.telem;
    if (!b.route || !page.frame || !t || t.leg == null || !b.track.n) return null;
    const pts = b.route.map((w) => page.frame.toNE(w.lat, w.lon));
    let total = 0, done = 0;
    for (let i = 0; i + 1 < pts.length; i++) {
      const [an, ae] = pts[i], [bn, be] = pts[i + 1];
      const L = Math.hypot(bn - an, be - ae);
      if (i < t.leg) done += L;
      if (i === t.leg && L > 0) {
        const u = ((b.track.last(1) - an) * (bn - an) + (b.track.last(2) - ae) * (be - ae)) / (L * L);
        done += L * Math.max(0, Math.min(1, u));
      }
      total += L;
    }
    return total > 0 ? (100 * done) / total : null;
  }

  function renderBoat(b) {
    const t = b.telem || {};
    const s = b.state || {};
    const m = s.mission || {};
    const fs = s.failsafe || {};
    const q = b.q;
    const status = b.status || "";
    setText(q(".status"), status);
    q(".status").classList.toggle("offline", status === "offline");
    setText(q(".mode"), t.flight_mode || (s.health || {}).flight_mode || "–");
    b.el.dataset.flightMode = t.flight_mode || "";
    setText(q(".mission"), `${t.mission_state || m.state || "–"}${m.interrupted ? ` (${m.interrupted})` : ""}${t.armed ? ", armed" : ""}`);
    const leg = t.leg ?? m.leg;
    let legText = "–";
    if (leg != null) {
      const pct = percentAlong(b) ?? (m.legs ? (100 * leg) / m.legs : null);
      legText = `${leg + 1}${m.legs ? ` of ${m.legs}` : ""}${pct == null ? "" : `, ${pct.toFixed(0)} %`}`;
    }
    setText(q(".leg"), legText);
    const c = s.control || {};
    setText(q(".control"), `${t.control_mode || c.active || "–"}${c.requested && c.requested !== c.active ? ` (asked ${c.requested})` : ""}${c.fallback_reason ? `: ${c.fallback_reason}` : ""}`);
    setText(q(".speed-v"), fmt(t.sog_m_s, 2, " m/s"));
    setText(q(".heading"), fmt(t.heading_deg, 0, "°"));
    const age = t.t ? Date.now() / 1000 - t.t : null;
    const quiet = b.lastMsg ? (performance.now() - b.lastMsg) / 1000 : null;
    setText(q(".age"), age == null ? "–" : `${fmt(Math.max(0, age), 1, " s")}${t.connected === false ? " (no autopilot)" : ""}`);
    q(".age").classList.toggle("error", (quiet != null && quiet > 2) || t.connected === false);
    setText(q(".battery"), fmt(t.battery_pct, 0, " %"));
    const w = t.wind, cu = t.current;
    setText(q(".wind"), w ? `${fmt(w.speed_m_s)}${w.sigma_m_s != null ? ` ± ${fmt(w.sigma_m_s)}` : ""} m/s from ${fmt(w.from_deg, 0)}°` : "–");
    setText(q(".current"), cu ? `${fmt(cu.speed_m_s, 2)}${cu.sigma_m_s != null ? ` ± ${fmt(cu.sigma_m_s, 2)}` : ""} m/s to ${fmt(cu.to_deg, 0)}°` : "–");
    setText(q(".xte"), fmt(t.xte_m, 2, " m"));
    setText(q(".sonar"), sonarText(b.sonar));
    // Failsafe: telemetry has the action in force at its rate; the state every condition.
    const action = t.failsafe || (fs.action && fs.action !== "continue" ? fs.action : null);
    setText(q(".fs-action"), action || "none");
    q(".failsafe").classList.toggle("active", !!action);
    setText(q(".fs-reason"), t.failsafe_reason || fs.reason || "");
    const conds = Array.isArray(fs.conditions) ? fs.conditions : [];
    const key = JSON.stringify(conds) + (fs.holding || "") + (fs.drift_since_hold_m ?? "");
    if (q(".fs-conditions").dataset.key !== key) {
      q(".fs-conditions").dataset.key = key;
      const lis = conds.map((cd) => {
        const li = document.createElement("li");
        li.textContent = `${cd.name} → ${cd.action}${cd.reason ? `: ${cd.reason}` : ""}`;
        return li;
      });
      if (fs.holding) lis.push(Object.assign(document.createElement("li"), { textContent: `holding: ${fs.holding}` }));
      if (fs.drift_since_hold_m != null) lis.push(Object.assign(document.createElement("li"), { textContent: `drift since hold ${fs.drift_since_hold_m} m${fs.drift_alarm ? " (ALARM)" : ""}` }));
      q(".fs-conditions").replaceChildren(...lis);
    }
    // Instrument counters by port, with the port's status from the state.
    const sensors = t.sensors || {};
    const status2 = (s.health || {}).sensors || {};
    const ports = [...new Set([...Object.keys(sensors), ...Object.keys(status2)])].sort();
    const rows = ports.map((p) => {
      const k = sensors[p] || {};
      return [p, String(status2[p] ?? ""), k.lines, k.parsed, k.bad_checksum, k.malformed, k.unknown_sentence, k.no_data];
    });
    const skey = JSON.stringify(rows);
    if (q(".sensors").dataset.key !== skey) {
      q(".sensors").dataset.key = skey;
      const head = ["port", "status", "lines", "parsed", "bad cksum", "malformed", "unknown", "no data"];
      const tr = (cells, tag) => { const r = document.createElement("tr"); for (const v of cells) { const c2 = document.createElement(tag); c2.textContent = v ?? "–"; r.append(c2); } return r; };
      q(".sensors").replaceChildren(...(rows.length ? [tr(head, "th"), ...rows.map((r) => tr(r, "td"))] : []));
    }
    const fl = b.fleet;
    let fleetText = "–";
    if (fl) {
      const k = fl.pieces.findIndex((p) => !["done", "moved"].includes(p.state));
      const piece = k >= 0 ? `piece ${k + 1} of ${fl.pieces.length} (${fl.pieces[k].state})` : "all pieces done";
      const left = typeof fl.left_m === "number" ? `, ${fl.left_m.toFixed(0)} m left` : "";
      const why = fl.reason ? ` (${fl.reason})` : fl.waiting_for ? ` (waiting for ${fl.waiting_for})` : "";
      fleetText = `${fl.survey}: ${fl.status || "?"}${why}, ${piece}${left}; units ${fl.units_done ?? "?"}/${fl.units ?? "?"}`;
    }
    setText(q(".fleet"), fleetText);
    b.el.dataset.trackPoints = String(b.track.n);
  }

  function renderPlot(b) {
    const r = b.xte;
    if (!r.n) return;
    const tNow = r.last(0);
    const [xs, ys] = b.xteView;
    let j = 0;
    for (let i = 0; i < r.n; i++) {
      const k = r.idx(i);
      if (r.cols[0][k] < tNow - XTE_WINDOW_S) continue;
      xs[j] = r.cols[0][k];
      ys[j] = r.cols[1][k];
      j++;
    }
    b.plot.setData([xs.subarray(0, j), ys.subarray(0, j)]);
  }

  setInterval(() => { for (const b of page.boats.values()) renderBoat(b); }, 250);
  setInterval(() => { if (!document.hidden) for (const b of page.boats.values()) renderPlot(b); }, 1000);

  // --- the broker ----------------------------------------------------------------------
  function topicParts(topic) {
    const root = page.root + "/";
    if (!topic.startsWith(root)) return null;
    return topic.slice(root.length).split("/");
  }

  function onMessage(topic, payload) {
    page.stats.messages++;
    const p = topicParts(topic);
    if (!p) return;
    if (p[0] === "fleet") {
      if (p[2] === "assignment") onAssignment(p[1], payload);
      return;
    }
    const [vid, kind] = p;
    let body = null;
    const text = new TextDecoder().decode(payload);
    if (kind === "status") {
      boat(vid).status = text;
      return;
    }
    try {
      body = JSON.parse(text);
    } catch {
      return; // not ours to judge: the daemon's payloads are JSON
    }
    if (kind === "telemetry") onTelemetry(boat(vid), body);
    else if (kind === "state") onState(boat(vid), body);
    else if (kind === "soundings") onSoundings(boat(vid), body);
    else if (kind === "cmd" && p[2] === "result" && page.boats.has(vid)) onResult(page.boats.get(vid), body);
  }

  function onAssignment(survey, payload) {
    // The fleet supervisor's retained assignment (companiond/fleet/model.py, Assignment):
    // {survey, origin: [lat, lon], units, units_done, boats: {vid: {status, reason,
    // waiting_for, pieces: [{id, waypoints: [[lat, lon], ...], state, leg, ...}]}},
    // left_m: {vid: m}}. Each boat's pieces are drawn in its colour.
    let a;
    try {
      a = JSON.parse(new TextDecoder().decode(payload));
    } catch {
      return;
    }
    if (!a || typeof a !== "object" || !a.boats || typeof a.boats !== "object") return;
    page.assignments.set(survey, a);
    if (Array.isArray(a.origin)) ensureFrame(Number(a.origin[0]), Number(a.origin[1]));
    for (const [vid, plan] of Object.entries(a.boats)) {
      if (!plan || typeof plan !== "object") continue;
      const b = boat(String(vid));
      const pieces = (Array.isArray(plan.pieces) ? plan.pieces : []).map((p) => ({
        id: p.id,
        state: String(p.state || ""),
        leg: p.leg,
        wps: (Array.isArray(p.waypoints) ? p.waypoints : [])
          .filter((w) => Array.isArray(w) && Number.isFinite(w[0]) && Number.isFinite(w[1]))
          .map(([lat, lon]) => ({ lat, lon })),
      }));
      b.fleet = {
        survey: String(a.survey || survey), status: plan.status, reason: plan.reason,
        waiting_for: plan.waiting_for, pieces, left_m: (a.left_m || {})[vid],
        units: a.units, units_done: a.units_done,
      };
      const current = pieces.find((p) => ["sent", "running"].includes(p.state));
      if (current && current.wps.length > 1) b.route = current.wps;
    }
    page.dirty = true;
  }

  function connect(url, username, password) {
    setText($("login-error"), "");
    const client = mqtt.connect(url, {
      protocolVersion: 5,
      username: username || undefined,
      password: password || undefined,
      clientId: `dashboard-${pageId}`, // the example broker makes it the account's name
      clean: true,
      reconnectPeriod: 2000,
      connectTimeout: 8000,
    });
    page.client = client;
    page.account = username;
    client.on("connect", () => {
      page.connected = true;
      $("login").hidden = true;
      $("main").hidden = false;
      $("conn").classList.add("ok");
      setText($("conn"), `connected to ${url}`);
      setText($("account"), username ? `as ${username}` : "anonymous");
      const r = page.root;
      client.subscribe(
        {
          [`${r}/+/status`]: { qos: 1 },
          [`${r}/+/telemetry`]: { qos: 0 },
          [`${r}/+/state`]: { qos: 1 },
          [`${r}/+/soundings`]: { qos: 1 },
          [`${r}/fleet/+/assignment`]: { qos: 1 },
          [`${r}/+/cmd/result/${username || "anonymous"}/${pageId}`]: { qos: 1 },
        },
        (err) => { if (err) setText($("conn"), `subscribe failed: ${err.message}`); },
      );
      for (const b of page.boats.values()) probe(b);
      page.dirty = true;
    });
    client.on("message", onMessage);
    client.on("close", () => {
      page.connected = false;
      $("conn").classList.remove("ok");
      if (!$("main").hidden) setText($("conn"), `broker lost, retrying (${url})`);
    });
    client.on("error", (err) => {
      setText($("login-error"), `${err.message || err}`);
      if (AUTH_CODES.has(err.code) || /not authori|bad user/i.test(String(err.message))) {
        client.end(true);
        $("login").hidden = false;
        $("main").hidden = true;
      }
    });
  }

  async function init() {
    const params = new URLSearchParams(location.search);
    let cfg = {};
    try {
      const res = await fetch("config.json", { cache: "no-store" });
      if (res.ok) cfg = await res.json();
    } catch {
      cfg = {}; // mosquitto's http_dir or a plain web server: no config.json, defaults
    }
    page.root = cfg.topic_root || "companiond";
    if (cfg.forcemap) {
      try {
        const res = await fetch("forcemap.json", { cache: "no-store" });
        if (!res.ok) throw new Error(`HTTP ${res.status}`);
        page.forcemap = await res.json();
        ensureFrame(page.forcemap.origin[0], page.forcemap.origin[1]);
        $("fmtools").hidden = false;
        $("fmfield").value = page.forcemap.fields.includes("current") ? "current" : "wind";
      } catch (e) {
        setText($("loaded"), `force map: not loaded (${e.message})`);
      }
    }
    const host = location.hostname || "127.0.0.1";
    $("broker").value = params.get("broker") || cfg.broker || `ws://${host}:9001`;
    $("username").value = params.get("user") || "";
    $("login").addEventListener("submit", (ev) => {
      ev.preventDefault();
      connect($("broker").value.trim(), $("username").value.trim(), $("password").value);
    });
    $("file").addEventListener("change", (ev) => loadFiles([...ev.target.files]));
    document.addEventListener("dragover", (ev) => ev.preventDefault());
    document.addEventListener("drop", (ev) => {
      ev.preventDefault();
      if (ev.dataTransfer && ev.dataTransfer.files.length) loadFiles([...ev.dataTransfer.files]);
    });
  }
  init();
})();
