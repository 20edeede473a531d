// The display page. NiiVue draws the volume, the slices through the tip, the 3-D view and the
// tip's meshes; this script feeds it (the live event stream, or a replay's track) and fills the
// panel. Everything the tests read is on `window.tiptrack`.
import { Niivue, NVMesh, SLICE_TYPE, SHOW_RENDER, MULTIPLANAR_TYPE } from "/vendor/niivue.js";

const $ = (id) => document.getElementById(id);
const TRAIL = 90; // outputs kept in the trail: 1.5 s at 60 Hz
const SHAFT_MM = 40; // the shaft drawn behind the tip, along its heading
const LATENCY_KEEP = 2000;
const NO_TIP_MS = 500; // a live page with no new tip for this long says so

const st = {
  scene: null, mode: "live", tip: null, pending: null, shown: null, painting: null, frozen: false,
  trail: [], latency: [], updates: [], frames: [], sensors: [], sensorWarnings: [], messages: [],
  volumeLoaded: false, ready: false, lastTipAt: 0, firstTipNs: null,
};
window.tiptrack = st;

function addMessage(text) {
  if (st.messages.includes(text)) return;
  st.messages.push(text);
  const li = document.createElement("li");
  li.textContent = text;
  $("messages").append(li);
}

// A problem only the page can see (the viewer could not read the volume, the target is outside
// it): shown here and said in the service's log.
function report(text) {
  addMessage(text);
  fetch("/api/log", { method: "POST", headers: { "Content-Type": "application/json" },
                      body: JSON.stringify({ message: text }) }).catch(() => {});
}

// --- geometry of the meshes (image mm) ---------------------------------------------------------
function unitSphere(nLat = 12, nLon = 20) {
  const pts = [], tris = [];
  for (let i = 0; i <= nLat; i++) {
    const th = (Math.PI * i) / nLat;
    for (let j = 0; j < nLon; j++) {
      const ph = (2 * Math.PI * j) / nLon;
      pts.push([Math.sin(th) * Math.cos(ph), Math.sin(th) * Math.sin(ph), Math.cos(th)]);
    }
  }
  for (let i = 0; i < nLat; i++) {
    for (let j = 0; j < nLon; j++) {
      const a = i * nLon + j, b = i * nLon + ((j + 1) % nLon), c = a + nLon, d = b + nLon;
      tris.push(a, c, b, b, c, d);
    }
  }
  return { pts, tris };
}
const SPHERE = unitSphere();

const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => scale(a, 1 / (norm(a) || 1));

// The 95 % ellipsoid: the unit sphere through the semi-axes (columns of axes_mm).
function ellipsoid(center, axes) {
  const pts = SPHERE.pts.map((u) => [0, 1, 2].map((r) => center[r] + axes[r][0] * u[0] + axes[r][1] * u[1] + axes[r][2] * u[2]));
  return { pts, tris: SPHERE.tris };
}

function ball(center, r) {
  return { pts: SPHERE.pts.map((u) => add(center, scale(u, r))), tris: SPHERE.tris };
}

// Tubes along a polyline (the trail, the shaft): `sides` vertices around each point.
function tube(points, r, sides = 6) {
  const pts = [], tris = [];
  if (points.length < 2) points = [points[0] || [0, 0, 0], add(points[0] || [0, 0, 0], [0, 0, 1e-3])];
  for (let i = 0; i < points.length; i++) {
    const t = unit(sub(points[Math.min(i + 1, points.length - 1)], points[Math.max(i - 1, 0)]));
    const helper = Math.abs(t[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
    const u = unit(cross(t, helper)), v = cross(t, u);
    for (let k = 0; k < sides; k++) {
      const a = (2 * Math.PI * k) / sides;
      pts.push(add(points[i], add(scale(u, r * Math.cos(a)), scale(v, r * Math.sin(a)))));
    }
  }
  for (let i = 0; i + 1 < points.length; i++) {
    for (let k = 0; k < sides; k++) {
      const a = i * sides + k, b = i * sides + ((k + 1) % sides), c = a + sides, d = b + sides;
      tris.push(a, b, c, b, d, c);
    }
  }
  return { pts, tris };
}

function merge(...parts) {
  const pts = [], tris = [];
  for (const p of parts) {
    const base = pts.length;
    pts.push(...p.pts);
    tris.push(...p.tris.map((i) => i + base));
  }
  return { pts, tris };
}

// --- NiiVue: the slices on one canvas, drawn every frame; the 3-D view on its own, drawn as
// often as the machine allows (every frame on a GPU; about once a second on a software renderer,
// so that the slices, which guide the hand, never wait for a volume rendering) ---------------------
const COMMON = {
  backColor: [0.07, 0.07, 0.07, 1], crosshairColor: [0, 1, 0, 1], crosshairWidth: 1, show3Dcrosshair: true,
  dragAndDropEnabled: false, isRadiologicalConvention: true, isColorbar: false, loadingText: "", logLevel: "error",
  isResizeCanvas: true,
};
const nv = new Niivue({ ...COMMON, multiplanarShowRender: SHOW_RENDER.NEVER, multiplanarLayout: MULTIPLANAR_TYPE.GRID,
                        meshThicknessOn2D: 6 });
const nv3d = new Niivue({ ...COMMON, meshXRay: 0.6, isResizeCanvas: false }); // sized by place3d
st.nv = nv;
st.nv3d = nv3d;
const meshes = { [0]: {}, [1]: {} };
const RENDER3D_SLOW_MS = 1000;
let next3d = 0; // when the 3-D view may be drawn again (slow renderer: it takes at most ~10 % of the time)
let drew3d = false;
let gapEma = 16.7;

function setMesh(name, geo, rgba, opacity) {
  const pts = new Float32Array(geo.pts.flat());
  const tris = new Uint32Array(geo.tris);
  [nv, nv3d].forEach((v, k) => {
    const m = meshes[k][name];
    if (m) {
      m.pts = pts;
      m.tris = tris;
      m.updateMesh(v.gl);
      return;
    }
    meshes[k][name] = new NVMesh(pts, tris, name, new Uint8Array(rgba), opacity, true, v.gl);
    v.addMesh(meshes[k][name]);
  });
}

// The 3-D canvas sits in the quadrant the slices leave free (the grid's bottom right).
function place3d() {
  const tiles = st.tiles();
  const sag = tiles.find((t) => t.axCorSag === 2), ax = tiles.find((t) => t.axCorSag === 0);
  const c = $("gl3d");
  if (!sag || !ax) { c.hidden = true; return; }
  const view = $("view").getBoundingClientRect();
  const left = sag.ltwh[0], top = ax.ltwh[1];
  const w = Math.max(50, view.width - left), h = Math.max(50, view.height - top), dpr = window.devicePixelRatio || 1;
  Object.assign(c.style, { left: `${left}px`, top: `${top}px`, width: `${w}px`, height: `${h}px` });
  c.width = Math.round(w * dpr);
  c.height = Math.round(h * dpr);
  c.hidden = false;
  if (nv3d.gl) nv3d.drawScene();
}

function setWindowLevel() {
  const w = Number($("win").value), l = Number($("lev").value);
  $("win-v").value = w;
  $("lev-v").value = l;
  if (!st.volumeLoaded) return;
  for (const v of [nv, nv3d]) {
    v.volumes[0].cal_min = l - w / 2;
    v.volumes[0].cal_max = l + w / 2;
    v.updateGLVolume();
  }
}

// Canvas pixel (CSS px) of an image-mm point in the tile of `sliceType` (tests compare the drawn
// tip marker with the projected truth through this).
st.canvasPos = (mm, sliceType = SLICE_TYPE.AXIAL) => {
  const hit = nv.frac2canvasPosWithTile(nv.mm2frac(mm), sliceType);
  if (!hit) return null;
  const dpr = nv.uiData.dpr || 1;
  return { x: hit.pos[0] / dpr, y: hit.pos[1] / dpr, tile: hit.tileIndex };
};
st.tiles = () => nv.screenSlices.map((s) => ({ ltwh: s.leftTopWidthHeight.map((v) => v / (nv.uiData.dpr || 1)), axCorSag: s.axCorSag }));
st.SLICE_TYPE = SLICE_TYPE;

// --- one fused tip onto the screen --------------------------------------------------------------
function applyTip(e) {
  const tip = e.tip_mm, h = unit(e.heading);
  if (e.trail_mm) {
    st.trail = e.trail_mm; // live: the service's last 1.5 s, whatever the page has drawn
  } else {
    st.trail.push(tip);
    if (st.trail.length > TRAIL) st.trail.shift();
  }
  if (st.volumeLoaded) {
    nv.scene.crosshairPos = nv.mm2frac(tip);
    nv3d.scene.crosshairPos = nv3d.mm2frac(tip);
  }
  setMesh("uncertainty", ellipsoid(tip, e.axes_mm), [0, 220, 255, 255], 0.45);
  setMesh("instrument", merge(tube([sub(tip, scale(h, SHAFT_MM)), tip], 0.9, 8), ball(tip, 1.4)), [255, 140, 0, 255], 1);
  setMesh("trail", tube(st.trail, 0.5), [255, 255, 255, 255], 0.7);
  const p = tip.map((v) => v.toFixed(1)).join(", ");
  $("tip-pos").textContent = p;
  $("tip-r95").textContent = `${e.r95_mm.toFixed(2)} mm (largest semi-axis)`;
  $("tip-sources").textContent = (e.sources || []).join(", ") || "–";
  const target = st.scene && st.scene.target_mm;
  if (target) {
    const d = sub(target, tip), ahead = dot(d, h), lateral = norm(sub(d, scale(h, ahead)));
    $("tip-target").textContent = `${norm(d).toFixed(1)} mm (ahead ${ahead.toFixed(1)}, lateral ${lateral.toFixed(1)})`;
  }
  st.shown = e;
  showWarnings();
}

// Freeze / resume the live display (the button; tests call these too).
st.freeze = () => { st.frozen = true; $("play").textContent = "resume"; };
st.resume = () => { st.frozen = false; $("play").textContent = "freeze"; showSensors(st.sensors); };

function showWarnings() {
  const w = [...((st.shown && st.shown.warnings) || [])];
  for (const s of st.sensorWarnings) if (!w.includes(s)) w.push(s);
  if (st.mode === "live" && st.lastTipAt && performance.now() - st.lastTipAt > NO_TIP_MS && !st.frozen) {
    w.unshift(`no fused tip for ${((performance.now() - st.lastTipAt) / 1000).toFixed(1)} s`);
  }
  const el = $("warning");
  el.hidden = w.length === 0;
  el.textContent = w.join(" · ");
}

// --- the sensor panel ---------------------------------------------------------------------------
function fmt(v, d = 1) { return v === null || v === undefined || Number.isNaN(v) ? "?" : Number(v).toFixed(d); }

function sensorDetail(s) {
  const lines = [];
  const rej = Object.entries(s.rejected || {}).filter(([, n]) => n > 0).map(([k, n]) => `${k.replace(/_/g, " ")} ${n}`);
  lines.push(`received ${s.received}, valid ${s.valid}` + (s.used !== undefined ? `, used ${s.used}` : "") +
             (rej.length ? `; rejected: ${rej.join(", ")}` : "; none rejected"));
  if (s.state !== "live" && s.ms_since_valid !== null && s.ms_since_valid !== undefined) {
    lines.push(`last valid ${fmt(s.ms_since_valid / 1000)} s ago`);
  }
  const c = s.clock;
  if (c && c.source === "online") {
    lines.push(`clock found online against ${c.reference}: ${fmt(c.offset_ms)} ± ${fmt(c.offset_sd_ms)} ms, ` +
               `${fmt(c.drift_ppm, 0)} ppm (${c.converged ? "converged" : "not converged yet"})`);
  } else if (c && c.source) {
    lines.push(`clock ${c.source}` + (c.offset_ms !== null && c.offset_ms !== undefined ? `: ${fmt(c.offset_ms)} ms` : ""));
  }
  if (s.bias_mm !== undefined && c && c.reference) {
    lines.push(`offset from ${c.reference} at the tip ${fmt(s.bias_mm, 2)} mm`);
  }
  if (s.disagreement) {
    lines.push(`disagreed with ${s.disagreement.with} ${s.disagreement.alarms}× (now ${fmt(s.disagreement.offset_mm)} mm)`);
  }
  if (s.em_distortion_mm !== undefined) {
    lines.push(`EM distortion at the tip ${fmt(s.em_distortion_mm, 2)}` +
               (s.em_distortion_sd_mm ? ` ± ${fmt(s.em_distortion_sd_mm, 2)}` : "") + " mm" +
               (s.em_method ? ` (${s.em_method})` : ""));
  }
  return lines;
}

function showSensors(rows) {
  const body = $("sensors").tBodies[0];
  body.replaceChildren(...rows.map((s) => {
    const tr = document.createElement("tr");
    tr.dataset.sensor = s.sensor;
    tr.dataset.state = s.state;
    const name = document.createElement("th");
    name.textContent = s.sensor;
    const td = document.createElement("td");
    const badge = document.createElement("span");
    badge.className = "state";
    badge.dataset.state = s.state;
    badge.textContent = s.state;
    td.append(badge);
    for (const line of sensorDetail(s)) {
      const div = document.createElement("div");
      div.className = "detail";
      div.textContent = line;
      td.append(div);
    }
    tr.append(name, td);
    return tr;
  }));
}

// --- the frame loop: at most one NiiVue draw per display frame, always the newest tip ----------
function frame(now) {
  requestAnimationFrame(frame);
  const gap = st.frames.length ? now - st.frames[st.frames.length - 1] : 16.7;
  gapEma = 0.9 * gapEma + 0.1 * gap;
  if (drew3d) { next3d = now + Math.max(RENDER3D_SLOW_MS, 9 * gap); drew3d = false; }
  st.frames.push(now);
  while (st.frames.length && now - st.frames[0] > 1000) st.frames.shift();
  if (st.painting) {
    // The draw issued in the previous frame has been presented by now: its pixels changed.
    const paintedMs = performance.timeOrigin + now;
    const e = st.painting;
    st.latency.push({ seq: e.seq, t_ns: e.t_ns, recv_ns: e.recv_ns, arrived_ms: e.arrived_ms, painted_ms: paintedMs });
    if (st.latency.length > LATENCY_KEEP) st.latency.shift();
    st.painting = null;
  }
  if (st.mode === "replay") replayStep(now);
  if (st.pending && !st.frozen) {
    const e = st.pending;
    st.pending = null;
    applyTip(e);
    nv.drawScene();
    if (gapEma < 25 || now >= next3d) {
      nv3d.drawScene();
      drew3d = true;
    }
    st.painting = e;
    st.updates.push(now);
    // A credit back for the next tip: the server sends no more than the page draws.
    if (st.mode === "live") fetch(`/api/ack?page=${st.page}`, { method: "POST" }).catch(() => {});
  }
  while (st.updates.length && now - st.updates[0] > 1000) st.updates.shift();
  if (Math.floor(now / 250) !== Math.floor((now - 17) / 250)) {
    showWarnings();
    const lat = st.latency.slice(-120).map((l) => l.painted_ms - l.t_ns / 1e6).sort((a, b) => a - b);
    const p95 = lat.length ? lat[Math.floor(0.95 * (lat.length - 1))] : NaN;
    $("rates").textContent = `${st.frames.length} fps · ${st.updates.length} tips/s` +
      (st.mode === "live" && lat.length ? ` · output→pixel p95 ${p95.toFixed(0)} ms` : "");
  }
}

// --- live ---------------------------------------------------------------------------------------
function live() {
  const page = crypto.randomUUID ? crypto.randomUUID() : String(Math.random()).slice(2);
  st.page = page;
  const es = new EventSource(`/events?page=${page}`);
  es.onmessage = (m) => {
    const e = JSON.parse(m.data);
    if (e.kind === "tip") {
      e.arrived_ms = performance.timeOrigin + performance.now();
      st.pending = e; // a newer tip replaces one not yet drawn: the page shows the newest
      st.lastTipAt = performance.now();
      st.tip = e;
      if (st.firstTipNs === null) st.firstTipNs = e.t_ns;
    } else if (e.kind === "sensors") {
      st.sensors = e.sensors;
      st.sensorWarnings = e.warnings || [];
      if (!st.frozen) showSensors(e.sensors); // frozen: the panel stays with the frame shown
    }
  };
  // EventSource reconnects by itself; say so only if it has not within a few seconds.
  let lost = null;
  es.onopen = () => { clearTimeout(lost); lost = null; };
  es.onerror = () => {
    if (lost === null) lost = setTimeout(() => addMessage("the stream from the service was interrupted"), 3000);
  };
  $("play").textContent = "freeze";
  $("play").onclick = () => (st.frozen ? st.resume() : st.freeze());
}

// --- replay: play / pause / seek over the whole track -------------------------------------------
const rp = { track: null, i: 0, playing: true, t0: 0, wall0: 0 };
st.replay = rp;

function replayEvent(i) {
  const t = rp.track;
  return { seq: i + 1, t_ns: t.t_ns[i], tip_mm: t.tip_mm[i], heading: t.heading[i], axes_mm: t.axes_mm[i],
           r95_mm: t.r95_mm[i], warnings: t.warnings[i], sources: [] };
}

function seekTo(i) {
  const t = rp.track;
  rp.i = Math.max(0, Math.min(t.t_ns.length - 1, i));
  st.trail = [];
  for (let k = Math.max(0, rp.i - TRAIL + 1); k < rp.i; k++) st.trail.push(t.tip_mm[k]);
  rp.t0 = t.t_ns[rp.i];
  rp.wall0 = performance.now();
  st.pending = replayEvent(rp.i);
}

function replayStep(now) {
  const t = rp.track;
  if (!t || !rp.playing) return;
  const want = rp.t0 + (now - rp.wall0) * 1e6;
  let i = rp.i;
  while (i + 1 < t.t_ns.length && t.t_ns[i + 1] <= want) i++;
  if (i !== rp.i) {
    for (let k = rp.i + 1; k < i; k++) { st.trail.push(t.tip_mm[k]); if (st.trail.length > TRAIL) st.trail.shift(); }
    rp.i = i;
    st.pending = replayEvent(i);
  }
  if (i + 1 >= t.t_ns.length) { rp.playing = false; $("play").textContent = "play"; }
  $("seek").value = String(rp.i);
  $("time").value = `${((t.t_ns[rp.i] - t.t_ns[0]) / 1e9).toFixed(2)} / ${((t.t_ns.at(-1) - t.t_ns[0]) / 1e9).toFixed(2)} s`;
}

async function replay() {
  rp.track = await (await fetch("/api/track")).json();
  const n = rp.track.t_ns.length;
  $("player-title").textContent = "Replay";
  $("seek").hidden = false;
  $("seek").max = String(n - 1);
  $("seek").oninput = () => seekTo(Number($("seek").value));
  $("play").textContent = "pause";
  $("play").onclick = () => {
    if (!rp.playing && rp.i + 1 >= n) seekTo(0);
    rp.playing = !rp.playing;
    if (rp.playing) { rp.t0 = rp.track.t_ns[rp.i]; rp.wall0 = performance.now(); }
    $("play").textContent = rp.playing ? "pause" : "play";
  };
  if (rp.track.sensors) showSensors(rp.track.sensors);
  if (n) seekTo(0);
}

// --- start --------------------------------------------------------------------------------------
async function main() {
  const scene = await (await fetch("/api/scene")).json();
  st.scene = scene;
  st.mode = scene.mode;
  $("title").textContent = scene.title || "tiptrack";
  $("mode").textContent = scene.mode === "live" ? "LIVE" : "REPLAY";
  for (const m of scene.messages) addMessage(m);
  for (const m of scene.page_reports || []) addMessage(m.message);
  $("win").oninput = setWindowLevel;
  $("lev").oninput = setWindowLevel;
  // No multisampling: crisp lines, and cheap on a software renderer.
  await nv.attachToCanvas($("gl"), false);
  await nv3d.attachToCanvas($("gl3d"), false);
  nv.setSliceType(SLICE_TYPE.MULTIPLANAR);
  nv3d.setSliceType(SLICE_TYPE.RENDER);
  if (scene.volume) {
    try {
      await nv.loadVolumes([{ url: scene.volume, colormap: "gray" }]);
      if (!nv.volumes.length) throw new Error("no image in it");
      await nv3d.loadVolumes([{ url: scene.volume, colormap: "gray" }]);
      st.volumeLoaded = true;
      setWindowLevel();
    } catch (err) {
      report(`volume ${scene.volume.split("/").pop()} could not be read by the viewer (${err && err.message ? err.message : err}); showing the tip without an image`);
    }
  } else {
    addMessage("no volume: the tip is shown without an image");
  }
  if (scene.target_mm) {
    setMesh("target", ball(scene.target_mm, 4), [255, 230, 0, 255], 1);
    if (st.volumeLoaded) {
      const f = nv.mm2frac(scene.target_mm);
      if ([0, 1, 2].some((k) => f[k] < 0 || f[k] > 1)) {
        report(`target ${scene.target_mm.map((v) => v.toFixed(1)).join(", ")} mm is outside the volume`);
      }
    }
  }
  nv3d.setRenderAzimuthElevation(120, 15);
  nv.drawScene();
  place3d();
  window.addEventListener("resize", () => requestAnimationFrame(place3d));
  nv3d.drawScene();
  if (scene.mode === "replay") await replay(); else live();
  requestAnimationFrame(frame);
  st.ready = true;
}

main().catch((err) => { report(`the display failed to start: ${err && err.message ? err.message : err}`); });
