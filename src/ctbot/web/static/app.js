// ctbot navigation GUI: a 2-D canvas slice viewer with overlays, the workflow panels and live updates.
// No build step, no dependency: see docs/server.md for why a plain canvas viewer was chosen.
//
// The safety chain, as the window keeps it (the server's half: ctbot.workflow.navigator):
// - the viewer draws exactly the server's current plan, or the operator's picks marked
//   "not planned" (grey, dashed); a pick made after a plan tells the server (POST /draft),
//   which voids every confirmation of the case in every window; the same holds for the
//   point-and-click mode's clicks (the needle's tip, the new target: POST /displacement);
// - ticking "I have checked the plan" records the digest of the plan shown and the
//   confirmation epoch of the view; Move sends both back, and is enabled only when the
//   server says a move is confirmable (motion.confirmable), the tick is for the plan shown
//   and no pick is unplanned. Why Move is disabled is listed under it;
// - a "confirmations_void" message for the case unticks the box and says why, and the
//   view reloads; a view whose epoch differs from the tick's withdraws it too;
// - the robot's state is shown as unknown while its link is down (nothing shown as current);
// - the emergency stop needs no token and no state: it is never disabled.
"use strict";

const $ = (id) => document.getElementById(id);
const S = {
  token: null, caseId: null, view: null, series: [], idx: 0, frame: 0, cache: new Map(), metas: new Map(),
  ww: 2000, wl: 300, zoom: 1, panX: 0, panY: 0,
  picks: { entry: null, target: null },
  picksDirty: false, // the picks are the operator's edits, not planned yet
  mode: "trajectory", // the motion the clicks plan: "trajectory" (entry, target) or "pac" (point and click: needle tip, new target)
  pac: { tip: null, target: null }, pacDirty: false, seenPacDigest: null, // the point-and-click clicks, as the picks
  plan: null, robot: {}, robotKey: "", robotSeq: 0, ws: null, wsOpen: false, refreshTimer: null, followLatest: true,
  lastRegUid: null, lastAlertUid: null, caseSeq: 0,
  tick: null, // the operator's confirmation: {digest, epoch} of the plan shown and of the view, when ticked
  voidEpoch: 0, // the highest confirmation epoch announced for the case: a view older than that is stale
  voidNote: null, // {withdrawn, reasons}: why the confirmation was withdrawn (shown until ticked again)
  moveInFlight: false, drawn: { mode: null }, regFailure: null, ctlFailure: null,
  measures: [], ruler: null, // rulers ({uid, frame, a: [r, c], b: [r, c], mm}) and the one being drawn
  undo: [], // the unplanned picks and clicks, in order: {set: "picks" | "pac", k, prev} (Delete undoes the last)
  knownCases: null, // case ids seen by this window: a new study's case is announced, never switched to silently
};

// ------------------------------------------------------------------ token and API

function loadToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { sessionStorage.setItem("ctbot-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
  S.token = sessionStorage.getItem("ctbot-token");
  if (!S.token) { $("token-dialog").hidden = false; return false; }
  return true;
}
$("token-form").addEventListener("submit", (e) => {
  e.preventDefault();
  sessionStorage.setItem("ctbot-token", $("token-input").value.trim());
  $("token-dialog").hidden = true; start();
});

// Every request of the window goes through here: a network failure (the server down) is one clear error
async function api(method, path, body) {
  let r;
  try {
    r = await fetch(path, {
      method, headers: { "Authorization": "Bearer " + S.token, ...(body ? { "Content-Type": "application/json" } : {}) },
      body: body ? JSON.stringify(body) : undefined,
    });
  } catch (e) { throw Object.assign(new Error(UNREACHABLE), { detail: String(e && e.message || e) }); }
  if (r.status === 401) { sessionStorage.removeItem("ctbot-token"); $("token-dialog").hidden = false; throw new Error("token refused"); }
  const ct = r.headers.get("content-type") || "";
  const data = ct.includes("json") ? await r.json() : await r.arrayBuffer();
  if (!r.ok) {
    const e = new Error((data && (data.error || JSON.stringify(data.detail))) || r.statusText);
    e.status = r.status; throw e;
  }
  return data;
}
const UNREACHABLE = "server unreachable — check that ctbot serve is running";

// What the operator should do, not the protocol's words: known technical fragments of robot and server
// messages are replaced by plain advice; the original text is kept as the detail (shown small, and logged).
const REST = "(?:[^;()]|\\([^()]*\\))*"; // the rest of a socket error: up to a ";", with its "(host, port)"
const errno = (codes) => new RegExp(`\\[Errno (${codes})\\]${REST}`, "gi");
const PLAIN = [
  [/(the robot is )?not started: send START_UP first/gi, "the robot is not started: ctbot starts it at the next move"],
  [/[;:,]?\s*(send START_UP( to reset| first)?|only START_UP \(the operator's reset\) releases it)/gi,
    ": the operator releases it (“Release robot”, or Reset after an emergency stop)"],
  [new RegExp(`${errno("111|61|10061").source}|Connection refused|Connect call failed${REST}`, "gi"),
    "the robot controller refuses the connection: check that it is switched on and running; ctbot retries by itself"],
  [new RegExp(`${errno("110|60|10060").source}|(Connection )?timed out`, "gi"), "the robot does not answer: check its power and network cable"],
  [new RegExp(`${errno("113|101|65|51|10065|10051").source}|No route to host|Network is unreachable`, "gi"),
    "the robot's network cannot be reached: check the network cable and the robot's address"],
  [new RegExp(`${errno("104|32|54|10054").source}|Connection reset by peer|Broken pipe|connection closed by peer${REST}`, "gi"),
    "the robot dropped the connection (restarted or switched off?): check the robot controller; ctbot reconnects by itself"],
  [errno("\\d+"), "a network error on the robot link: check the robot's power and cable"],
  [/Failed to fetch|NetworkError when attempting to fetch resource\.?|Load failed/g, UNREACHABLE],
];
function plain(text) {
  text = String(text ?? "");
  let out = text;
  const raw = []; // the technical fragments replaced, in order, once each
  for (const [re, say] of PLAIN) out = out.replace(re, (m) => { const t = m.replace(/^[;:,]?\s*/, ""); if (!raw.includes(t)) raw.push(t); return say; });
  out = out.replace(/::/g, ":").replace(/: :/g, ":");
  return out === text ? { text } : { text: out, detail: raw.join(" · ") };
}

// ------------------------------------------------------------------ geometry

function inv4(T) { // rigid inverse
  const R = [[T[0][0], T[1][0], T[2][0]], [T[0][1], T[1][1], T[2][1]], [T[0][2], T[1][2], T[2][2]]];
  const t = [T[0][3], T[1][3], T[2][3]];
  const ti = R.map((row) => -(row[0] * t[0] + row[1] * t[1] + row[2] * t[2]));
  return [[...R[0], ti[0]], [...R[1], ti[1]], [...R[2], ti[2]], [0, 0, 0, 1]];
}
function apply(T, p) { return [0, 1, 2].map((i) => T[i][0] * p[0] + T[i][1] * p[1] + T[i][2] * p[2] + T[i][3]); }
function rcToPatient(meta, r, c) {
  const x = c * meta.pixel_spacing[1], y = r * meta.pixel_spacing[0];
  return apply(meta.patient_T_slice, [x, y, 0]);
}
function patientToRc(meta, p) { // returns [row, col, z_mm]
  const s = apply(inv4(meta.patient_T_slice), p);
  return [s[1] / meta.pixel_spacing[0], s[0] / meta.pixel_spacing[1], s[2]];
}
const axis = (T, j) => [T[0][j], T[1][j], T[2][j]];
// The patient direction a unit vector (LPS) points to, as scanner consoles and Slicer letter it: L/R, P/A, S/I,
// strongest first (an oblique direction gets two or three letters)
function dirLetters(v) {
  const names = [["L", "R"], ["P", "A"], ["S", "I"]];
  return [0, 1, 2].map((i) => [Math.abs(v[i]), names[i][v[i] > 0 ? 0 : 1]]).filter(([a]) => a > 0.26)
    .sort((a, b) => b[0] - a[0]).map(([, l]) => l).join("");
}
// The slice's position along its normal (mm): ImagePositionPatient · (row cosines × column cosines)
function slicePosition(meta) { const T = meta.patient_T_slice, n = axis(T, 2); return T[0][3] * n[0] + T[1][3] * n[1] + T[2][3] * n[2]; }


// ------------------------------------------------------------------ image loading and drawing

const canvas = $("view"), ctx = canvas.getContext("2d");
const off = document.createElement("canvas"), offCtx = off.getContext("2d");

// One image per (instance, frame): an Enhanced multi-frame instance holds many slices.
const key = (uid, frame) => `${uid}#${frame}`;
async function loadImage(uid, frame = 0) {
  const k = key(uid, frame);
  if (S.cache.has(k)) return S.cache.get(k);
  const q = `?frame=${frame}`;
  const [meta, buf] = await Promise.all([api("GET", `/api/instances/${uid}${q}`), api("GET", `/api/instances/${uid}/pixels${q}`)]);
  const item = { meta, px: new Float32Array(buf) };
  S.cache.set(k, item);
  if (S.cache.size > 400) S.cache.delete(S.cache.keys().next().value);
  return item;
}
// The instance's metadata only (its registration or control result), for the panels.
async function loadMeta(uid) {
  const it = S.cache.get(key(uid, 0));
  if (it) return it.meta;
  if (S.metas.has(uid)) return S.metas.get(uid);
  const m = await api("GET", `/api/instances/${uid}?frame=0`);
  if (m.registration || m.control || m.processing) S.metas.set(uid, m);
  return m;
}
// Every reason the API gives for a failure of this instance
function failureReason(meta) {
  const reg = meta && meta.registration, ctl = meta && meta.control, proc = meta && meta.processing;
  return (reg && reg.status !== "ok" && reg.reason) || (ctl && ctl.status !== "ok" && ctl.reason) ||
    (proc && proc.status !== "ok" && proc.reason) || "no reason given";
}

function current() { return S.series[S.idx] ? S.cache.get(key(S.series[S.idx].sop_uid, S.frame)) : null; }

// The view is drawn in CSS pixels (V.w × V.h, what the page shows) on a backing store of V.w·dpr × V.h·dpr
// device pixels: sharp at any devicePixelRatio, never stretched. All canvas coordinates below are CSS px.
const V = { w: canvas.width, h: canvas.height, dpr: 1 };
function sizeCanvas() {
  const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  if (!(r.width > 0 && r.height > 0)) return;
  const bw = Math.round(r.width * dpr), bh = Math.round(r.height * dpr);
  if (canvas.width !== bw || canvas.height !== bh) { canvas.width = bw; canvas.height = bh; }
  V.w = r.width; V.h = r.height; V.dpr = bw / r.width;
}
new ResizeObserver(() => draw()).observe(canvas);
// the window moved to a screen of another pixel ratio (or the page zoomed): redraw at the new resolution
(function watchPixelRatio() {
  matchMedia(`(resolution: ${window.devicePixelRatio || 1}dppx)`).addEventListener("change", () => { draw(); watchPixelRatio(); }, { once: true });
})();
setInterval(() => { if (Math.abs((window.devicePixelRatio || 1) - V.dpr) > 0.01) draw(); }, 1000); // where no media event comes
// the canvas's CSS size changed (the panels beside it filled in, the window resized): redraw at once,
// or the old backing store is shown stretched and view coordinates (picks, zoom) use the old size
new ResizeObserver(() => {
  const r = canvas.getBoundingClientRect();
  if (Math.abs(r.width - V.w) > 0.5 || Math.abs(r.height - V.h) > 0.5) draw();
}).observe(canvas);
// client (page) px of a mouse event -> view px
function eventXY(e) { const rect = canvas.getBoundingClientRect(); return [e.clientX - rect.left, e.clientY - rect.top]; }

function toCanvas(r, c, meta) { // image (row, col) -> view px
  const s = Math.min(V.w / meta.cols, V.h / meta.rows) * S.zoom;
  const ox = (V.w - meta.cols * s) / 2 + S.panX, oy = (V.h - meta.rows * s) / 2 + S.panY;
  return [ox + (c + 0.5) * s, oy + (r + 0.5) * s, s];
}
function fromCanvas(x, y, meta) {
  const s = Math.min(V.w / meta.cols, V.h / meta.rows) * S.zoom;
  const ox = (V.w - meta.cols * s) / 2 + S.panX, oy = (V.h - meta.rows * s) / 2 + S.panY;
  return [(y - oy) / s - 0.5, (x - ox) / s - 0.5];
}
// Zoom by `factor` about view point (x, y): the image point under it stays under it
// (while the slice shown is still loading, the geometry of the last one drawn: a series' slices
// share it, and the zoom must not jump to the centre because a new slice arrived meanwhile)
function zoomAt(x, y, factor) {
  const z = Math.max(0.25, Math.min(20, S.zoom * factor)), it = current(), meta = it ? it.meta : S.lastMeta;
  if (!meta) { S.zoom = z; draw(); return; }
  const [r, c] = fromCanvas(x, y, meta);
  S.zoom = z;
  const [x1, y1] = toCanvas(r, c, meta);
  S.panX += x - x1; S.panY += y - y1;
  draw();
}
const layer = (name) => $(`layer-${name}`).checked;

function draw() {
  sizeCanvas();
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.setTransform(V.dpr, 0, 0, V.dpr, 0, 0);
  S.drawn = { mode: null }; S.placed = []; S.marks = []; S.pending = [];
  const it = current();
  annotate(it);
  if (!it) return;
  const { meta, px } = it;
  S.lastMeta = meta;
  if (off.width !== meta.cols || off.height !== meta.rows) { off.width = meta.cols; off.height = meta.rows; }
  const img = offCtx.createImageData(meta.cols, meta.rows), d = img.data;
  const lo = S.wl - S.ww / 2, k = 255 / Math.max(S.ww, 1e-6);
  for (let i = 0, j = 0; i < px.length; i++, j += 4) {
    let v = (px[i] - lo) * k; v = v < 0 ? 0 : v > 255 ? 255 : v;
    d[j] = d[j + 1] = d[j + 2] = v; d[j + 3] = 255;
  }
  offCtx.putImageData(img, 0, 0);
  const [x0, y0, s] = toCanvas(-0.5, -0.5, meta);
  ctx.imageSmoothingEnabled = s * V.dpr < 2;
  ctx.drawImage(off, x0, y0, meta.cols * s, meta.rows * s);
  drawOverlay(meta, s);
  if (layer("measure")) drawMeasures(meta);
  placeLabels();
  drawBanner(meta);
}

// The corners and edges of the view, as a scanner console shows them: patient, series, position, W/L, orientation
function annotate(it) {
  const v = S.view, pat = (v && v.patient) || {}, inst = S.series[S.idx];
  $("ann-tl").textContent = v ? `${pat.name || "anonymous"}\nID ${pat.id || "—"}` +
    (inst ? `\nSe ${inst.series_number ?? "?"}${inst.series_description ? ` ${inst.series_description}` : ""} · Im ${inst.instance_number ?? "?"}` : "") : "";
  if (!it) { for (const k of ["top", "bottom", "left", "right"]) $(`ori-${k}`).textContent = ""; $("ann-br").textContent = ""; return; }
  const T = it.meta.patient_T_slice, x = axis(T, 0), y = axis(T, 1), neg = (a) => a.map((u) => -u);
  // the image's +col direction points right on screen, +row down (no flip, no rotation)
  $("ori-right").textContent = dirLetters(x); $("ori-left").textContent = dirLetters(neg(x));
  $("ori-bottom").textContent = dirLetters(y); $("ori-top").textContent = dirLetters(neg(y));
  $("ann-br").textContent = `z ${slicePosition(it.meta).toFixed(1)} mm\nW ${Math.round(S.ww)} L ${Math.round(S.wl)}\nzoom ${S.zoom.toFixed(2)}×`;
}

// Rulers: the distance between two points of one slice, in patient mm (anisotropic pixels included)
const rulerMm = (meta, a, b) => Math.hypot(...rcToPatient(meta, a[0], a[1]).map((v, i) => v - rcToPatient(meta, b[0], b[1])[i]));
function drawMeasures(meta) {
  const uid = S.series[S.idx].sop_uid;
  const here = S.measures.filter((m) => m.uid === uid && m.frame === S.frame);
  if (S.ruler && S.ruler.uid === uid && S.ruler.frame === S.frame && S.ruler.b) here.push(S.ruler);
  for (const m of here) {
    const a = toCanvas(m.a[0], m.a[1], meta), b = toCanvas(m.b[0], m.b[1], meta);
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.strokeStyle = "#ffd27f"; ctx.lineWidth = 1.5;
    if (m === S.ruler) ctx.setLineDash([4, 3]);
    ctx.stroke(); ctx.setLineDash([]);
    for (const p of [a, b]) { cross(p[0], p[1], 4, "#ffd27f"); mark(p[0], p[1], 4); }
    label((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, `${rulerMm(meta, m.a, m.b).toFixed(1)} mm`, "#ffd27f", 3);
  }
}

function circle(x, y, r, color, width = 1.5) { ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.strokeStyle = color; ctx.lineWidth = width; ctx.stroke(); }
function cross(x, y, r, color) { ctx.beginPath(); ctx.moveTo(x - r, y); ctx.lineTo(x + r, y); ctx.moveTo(x, y - r); ctx.lineTo(x, y + r); ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.stroke(); }
// Labels are placed after every mark of the slice is drawn, each where it overlaps no other label and no
// mark: beside its point if free, else further out (on a ring of candidate spots) with a leader line.
const LABEL_H = 13;
function mark(x, y, r) { S.marks.push([x - r, y - r, x + r, y + r]); } // a drawn mark labels must not hide
function label(x, y, text, color, r = 0) { S.pending.push({ x, y, text, color, r }); } // (x, y): the point labelled, r: its mark's radius
const overlaps = (a, b) => a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3];
function placeLabels() {
  ctx.font = "12px monospace";
  const angles = [-0.35, 0.35, Math.PI - 0.35, Math.PI + 0.35, -Math.PI / 2, Math.PI / 2, -0.9, 0.9, Math.PI - 0.9, Math.PI + 0.9, 0, Math.PI];
  for (const L of S.pending) {
    const w = ctx.measureText(L.text).width + 2;
    let best = null;
    for (const ring of [L.r + 3, L.r + 14, L.r + 28, L.r + 46, L.r + 70, L.r + 100]) {
      for (const a of angles) {
        const px = L.x + ring * Math.cos(a), py = L.y + ring * Math.sin(a);
        // the box's near side touches the candidate point
        const bx = Math.cos(a) >= 0 ? px : px - w, by = Math.abs(Math.sin(a)) < 0.3 ? py - LABEL_H / 2 : Math.sin(a) > 0 ? py : py - LABEL_H;
        const box = [bx, by, bx + w, by + LABEL_H];
        if (box[0] < 1 || box[1] < 1 || box[2] > V.w - 1 || box[3] > V.h - 1) continue; // whole, in the view
        if (S.placed.some((p) => overlaps(p.box, box)) || S.marks.some((m) => overlaps(m, box))) continue;
        best = { box, ring, a }; break;
      }
      if (best) break;
    }
    if (!best) { // nowhere free: at its point, clipped into the view
      const bx = Math.max(1, Math.min(L.x + L.r + 3, V.w - w - 1)), by = Math.max(1, Math.min(L.y - LABEL_H / 2, V.h - LABEL_H - 1));
      best = { box: [bx, by, bx + w, by + LABEL_H], ring: 0 };
    }
    const [bx, by] = best.box;
    if (best.ring > L.r + 3) { // a leader line from the mark's edge to the label
      const cx = Math.max(best.box[0], Math.min(L.x, best.box[2])), cy = Math.max(best.box[1], Math.min(L.y, best.box[3]));
      const d = Math.hypot(cx - L.x, cy - L.y) || 1;
      ctx.beginPath(); ctx.moveTo(L.x + (cx - L.x) * L.r / d, L.y + (cy - L.y) * L.r / d); ctx.lineTo(cx, cy);
      ctx.strokeStyle = L.color; ctx.lineWidth = 1; ctx.stroke();
    }
    ctx.fillStyle = "rgba(0,0,0,.55)"; ctx.fillRect(bx, by, best.box[2] - bx, LABEL_H);
    ctx.fillStyle = L.color; ctx.fillText(L.text, bx + 1, by + LABEL_H - 3);
    S.placed.push({ box: best.box, text: L.text });
  }
  S.pending = [];
}
function banner(lines, color) { // text on a dark band at the top of the image
  ctx.font = "13px sans-serif";
  const out = [];
  for (const line of lines) { // wrap to the view's width
    let cur = "";
    for (const w of line.split(" ")) {
      if (cur && ctx.measureText(cur + " " + w).width > V.w - 16) { out.push(cur); cur = w; } else cur = cur ? cur + " " + w : w;
    }
    out.push(cur);
  }
  const h = 8 + 17 * out.length;
  ctx.fillStyle = "rgba(0,0,0,.75)"; ctx.fillRect(0, 0, V.w, h);
  ctx.fillStyle = color; out.forEach((t, i) => ctx.fillText(t, 8, 20 + 17 * i));
  $("ann-tl").style.top = $("ori-top").style.top = `${h + 4}px`; // the corner texts move below it
}

const UNPLANNED = "#b8b8b8";
const isPac = (p) => !!p && p.kind === "displacement"; // a point-and-click plan: the needle moved from the clicked tip to the clicked target
// The operator's picks (or point-and-click clicks), when they are not the plan (edited since, or never planned)
function unplannedTraj() { return !!(S.picks.entry || S.picks.target) && (S.picksDirty || !S.plan); }
function unplannedPac() { return !!(S.pac.tip || S.pac.target) && (S.pacDirty || !isPac(S.plan)); }
function unplanned() { return unplannedTraj() || unplannedPac(); }
// The clicks a displacement plan was made from (none for any other plan); its tip may be the detected one
function pacFromPlan(p) {
  if (!isPac(p)) return { tip: null, target: null };
  const data = (S.view && S.view.case.data) || {}, seen = data.needle || data.control, t = p.displacement.tip_patient;
  const detected = !!(seen && seen.tip_patient && Math.hypot(...t.map((v, i) => v - seen.tip_patient[i])) < 0.01);
  return { tip: { patient: t, detected }, target: { patient: p.displacement.target_patient } };
}
function arrow(a, b, color) { // a line from a to b (canvas px) with its head at b
  const ang = Math.atan2(b[1] - a[1], b[0] - a[0]), h = 12;
  ctx.beginPath(); ctx.moveTo(b[0], b[1]);
  ctx.lineTo(b[0] - h * Math.cos(ang - 0.4), b[1] - h * Math.sin(ang - 0.4));
  ctx.lineTo(b[0] - h * Math.cos(ang + 0.4), b[1] - h * Math.sin(ang + 0.4)); ctx.closePath();
  ctx.fillStyle = color; ctx.fill();
}

function drawOverlay(meta, s) {
  const reg = meta.registration;
  const R = Math.max(6, 2.5 * s);
  if (reg && layer("spots")) { // this slice's own result, and nothing of another slice's registration
    for (const u of reg.unmatched_spots || []) { const [x, y] = toCanvas(u.row, u.col, meta); circle(x, y, R, "#ffd000"); mark(x, y, R); }
    for (const p of reg.predicted || []) { if (!p.inside) continue; const [x, y] = toCanvas(p.row, p.col, meta); cross(x, y, R * 0.8, "#00e5ff"); }
    for (const m of reg.matches || []) {
      const [x, y] = toCanvas(m.row, m.col, meta); circle(x, y, R, "#39ff6a", 2); mark(x, y, R);
      label(x, y, `${m.rod} ${(m.residual_mm * 1000).toFixed(0)}µm`, "#39ff6a", R);
    }
  }
  if (layer("plan")) drawPlan(meta);
  if (layer("needle")) {
    if (S.manualTip && S.manualTip.uid === S.series[S.idx].sop_uid && S.manualTip.frame === S.frame) {
      const [x, y] = toCanvas(S.manualTip.row, S.manualTip.col, meta); circle(x, y, 6, "#ffffff", 2); mark(x, y, 6); label(x, y, "your tip", "#ffffff", 6);
    }
    const ctl = meta.control;
    if (ctl && ctl.tip_rc && (ctl.frame ?? 0) === S.frame) {
      const [x, y] = toCanvas(ctl.tip_rc[0], ctl.tip_rc[1], meta); cross(x, y, 10, "#ff00ff"); mark(x, y, 10); label(x, y, "needle tip", "#ff00ff", 10);
    }
  }
}

// the trajectory (or the point-and-click move): exactly the server's plan, or the unplanned picks, marked as such
function drawPlan(meta) {
  const plan = S.plan, pts = [];
  let mode = null, pac = false;
  if (unplanned()) {
    mode = "unplanned"; pac = unplannedPac();
    if (pac) { for (const k of ["tip", "target"]) if (S.pac[k]) pts.push([k, S.pac[k].patient, UNPLANNED]); }
    else for (const k of ["entry", "target"]) if (S.picks[k]) pts.push([k, S.picks[k].patient, UNPLANNED]);
  } else if (isPac(plan)) {
    mode = "displacement"; pac = true;
    pts.push(["tip", plan.displacement.tip_patient, "#4da3ff"], ["target", plan.displacement.target_patient, "#ff4d4d"]);
  } else if (plan && plan.entry_patient) {
    mode = "plan";
    pts.push(["entry", plan.entry_patient, "#4da3ff"], ["target", plan.target_patient, "#ff4d4d"]);
  }
  const at = (k) => (pts.find((p) => p[0] === k) || [])[1] || null;
  S.drawn = pac ? { mode, digest: mode === "displacement" ? plan.digest : null, tip: at("tip"), target: at("target") }
    : { mode, digest: mode === "plan" ? plan.digest : null, entry: at("entry"), target: at("target") };
  const proj = pts.map(([k, p, col]) => [k, patientToRc(meta, p), col]);
  if (proj.length === 2) {
    const [a, b] = [toCanvas(proj[0][1][0], proj[0][1][1], meta), toCanvas(proj[1][1][0], proj[1][1][1], meta)];
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    if (mode === "unplanned") { ctx.setLineDash([3, 7]); ctx.strokeStyle = UNPLANNED; }
    else {
      ctx.setLineDash(Math.abs(proj[0][1][2]) > 1 || Math.abs(proj[1][1][2]) > 1 ? [6, 4] : []);
      ctx.strokeStyle = plan.status === "ok" ? "#ff9d00" : "#ff4d4d";
    }
    ctx.lineWidth = 2; ctx.stroke(); ctx.setLineDash([]);
    if (pac) arrow(a, b, ctx.strokeStyle); // the needle's tip moves from a to b
    if (mode === "unplanned" && !pac) label((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, "not planned", UNPLANNED, 4);
  }
  // the clicked tip is named apart from the control scan's measured one (magenta "needle tip")
  const name = (k) => k === "tip" ? (S.pac.tip && S.pac.tip.detected ? "tip (detected)" : "tip (clicked)") : pac && k === "target" ? "new target" : k;
  for (const [k, rc, col] of proj) {
    const [x, y] = toCanvas(rc[0], rc[1], meta);
    circle(x, y, 7, col, 2.5); mark(x, y, 7);
    label(x, y, `${name(k)}${mode === "unplanned" ? " (not planned)" : ""}${Math.abs(rc[2]) > 1 ? ` (${rc[2].toFixed(1)} mm off slice)` : ""}`, col, 7);
  }
}

// a failure is said on the image itself, whatever the layers
function drawBanner(meta) {
  $("ann-tl").style.top = $("ori-top").style.top = "";
  const reg = meta.registration, ctl = meta.control;
  const alert = S.view && S.view.case.data.registration_alert;
  const isAlert = alert && S.series[S.idx] && alert.sop_instance_uid === S.series[S.idx].sop_uid;
  if (reg && reg.status !== "ok") banner([`${isAlert ? "NEWER REGISTRATION SCAN FAILED" : "Registration failed on this slice"}: ${reg.reason || "no reason given"}`], "#ff8080");
  else if (ctl && ctl.status !== "ok") banner([`Needle not measured: ${ctl.reason || "no reason given"}`], "#ff8080");
  else if (!reg && !ctl && meta.processing && meta.processing.status !== "ok") banner([`Not processed: ${failureReason(meta)}`], "#ff8080");
}

// Show instance i at frame f (f < 0: its last frame; clamped to the frames it has).
async function showIndex(i, f = 0) {
  if (!S.series.length) { $("slice-info").textContent = "no image"; draw(); return; }
  S.idx = Math.max(0, Math.min(S.series.length - 1, i));
  $("slice").max = S.series.length - 1; $("slice").value = S.idx;
  const inst = S.series[S.idx], seq = S.showSeq = (S.showSeq || 0) + 1;
  S.wantFrame = f; // what is being shown (S.frame: what is drawn, until it has loaded)
  let it;
  try {
    const n = (await loadImage(inst.sop_uid, 0)).meta.n_frames || 1;
    f = Math.max(0, Math.min(n - 1, f < 0 ? n - 1 : f));
    it = await loadImage(inst.sop_uid, f);
  } catch (e) { $("slice-info").textContent = "cannot load: " + e.message; return; }
  if (seq !== S.showSeq) return; // a later request to show something else has been made meanwhile
  S.frame = f;
  const m = it.meta, reg = m.registration, ctl = m.control, n = m.n_frames || 1;
  let what = "";
  if (reg) {
    what = reg.status === "ok" ? ` · ${reg.status}${reg.n_rods ? ` (${reg.n_rods} rods)` : ""}` : ` · ${reg.status}: ${reg.reason || "no reason given"}`;
    // detector-only, not usable: the server re-measures the slice now that it is open, the final result follows
    if (reg.provisional) what += " · provisional — being re-measured";
  } else if (ctl) what = ctl.status === "ok" ? " · needle measured" : ` · needle not measured: ${ctl.reason || "no reason given"}`;
  else if (m.processing && m.processing.status !== "ok") what = ` · ${m.processing.status}: ${failureReason(m)}`;
  else if (!inst.reg_status) what = " · registering…";
  const ser = S.series.filter((x) => x.series_uid === inst.series_uid), k = ser.indexOf(inst);
  $("series-select").value = inst.series_uid || "";
  $("slice-info").textContent = `Se ${inst.series_number ?? "?"} · ${k + 1}/${ser.length} · #${inst.instance_number ?? "?"}` +
    (n > 1 ? ` · frame ${f + 1}/${n}` : "") + ` · z ${slicePosition(m).toFixed(1)} mm · ${inst.role}` + what;
  draw();
}

// The case's images as a console lists them: grouped by series (in the order the series arrived), each series
// sorted by position along its slice normal (then instance number), not by arrival
function sortedSeries(insts) {
  const first = new Map();
  for (const i of insts) { const k = i.series_uid || ""; if (!first.has(k) || i.seq < first.get(k)) first.set(k, i.seq); }
  const num = (v) => (v == null || !Number.isFinite(v) ? Infinity : v), diff = (a, b) => (a === b ? 0 : a - b);
  return [...insts].sort((a, b) => diff(first.get(a.series_uid || ""), first.get(b.series_uid || "")) ||
    diff(num(a.position_mm), num(b.position_mm)) || diff(num(a.instance_number), num(b.instance_number)) || a.seq - b.seq);
}
// The index of the image that arrived last
const latestIdx = () => S.series.reduce((best, x, i) => (x.seq > S.series[best].seq ? i : best), 0);
function renderSeriesSelect() {
  const sel = $("series-select"), groups = [];
  for (const i of S.series) { const g = groups.find((x) => x.uid === (i.series_uid || "")); if (g) g.n++; else groups.push({ uid: i.series_uid || "", i, n: 1 }); }
  const keyOf = JSON.stringify(groups.map((g) => [g.uid, g.n]));
  if (sel.dataset.key === keyOf) return;
  sel.dataset.key = keyOf; sel.innerHTML = "";
  for (const g of groups) {
    const o = document.createElement("option"); o.value = g.uid;
    o.textContent = `Se ${g.i.series_number ?? "?"}${g.i.series_description ? ` ${g.i.series_description}` : ""} · ${g.i.role} · ${g.n} img`;
    sel.appendChild(o);
  }
  sel.hidden = groups.length === 0;
  if (S.series[S.idx]) sel.value = S.series[S.idx].series_uid || "";
}

// One step through the series: frame by frame inside a multi-frame instance, then on to the next instance.
function step(d) {
  S.followLatest = false;
  const it = current(), n = it ? (it.meta.n_frames || 1) : 1;
  if (d > 0 && S.frame < n - 1) return showIndex(S.idx, S.frame + 1);
  if (d < 0 && S.frame > 0) return showIndex(S.idx, S.frame - 1);
  if (S.idx + d < 0 || S.idx + d >= S.series.length) return;
  return showIndex(S.idx + d, d > 0 ? 0 : -1);
}

// ------------------------------------------------------------------ panels

const instNo = (uid) => (S.series.find((i) => i.sop_uid === uid) || {}).instance_number ?? "?";
function words(reg) {
  if (!reg) {
    const f = S.regFailure;
    if (f) return [`No usable registration yet: image #${f.inst.instance_number ?? "?"} failed: ${sentence(f.reason)} ` +
      "Send a registration scan with the fiducial in the field of view.", "bad"];
    if (S.series.some((i) => i.reg_provisional))
      return ["No registration yet: provisional results only, being re-measured. The registration follows.", "warn"];
    return ["No registration scan yet. Send one from the scanner.", ""];
  }
  if (reg.status !== "ok") return [`Registration failed: ${reg.reason || "unknown reason"}`, "bad"];
  if (reg.provisional) return ["Registration provisional — being re-measured: not usable yet.", "warn"];
  const tre = reg.predicted_tre_mm;
  const q = tre == null ? "" : tre < 0.5 ? "excellent" : tre < 1.0 ? "good" : tre < 1.5 ? "acceptable" : "poor";
  return [`Robot registered: ${reg.n_rods} of ${reg.rods_expected ?? "?"} rods matched, residual ${(reg.rms_residual_mm ?? 0).toFixed(3)} mm ` +
    `(${(reg.rms_residual_px ?? 0).toFixed(2)} px). Predicted error 80 mm from the fiducial: ${tre?.toFixed(2)} mm — ${q} quality. ` +
    (reg.joint ? jointWords(reg.joint) :
      `From image #${instNo(reg.sop_instance_uid)}${reg.frame ? ` frame ${reg.frame}` : ""}.`), tre != null && tre < 1.5 ? "good" : "warn"];
}
// a registration made jointly from the slices of a series: how many, and those left out with why
function jointWords(j) {
  const out = (j.slices_rejected || []).map((x) => `image #${instNo(x.sop_instance_uid)}${x.frame ? ` frame ${x.frame}` : ""}: ${x.reason}`);
  return `Joint registration of the series: ${j.n_slices} of ${j.n_inputs} slices used` +
    (out.length ? `; left out ${out.join("; ")}` : "") + ".";
}
const sentence = (t) => /[.?!]$/.test(t) ? t : t + "."; // a reason ends a sentence once
// Every status box and message says what to do (plain()); the technical text, when replaced, is a "details" line
function say(b, text, detail) {
  const p = plain(text); b.textContent = p.text;
  const d = [p.detail, detail].filter(Boolean).join(" · ");
  if (d) { const e = document.createElement("div"); e.className = "details"; e.textContent = `details: ${d}`; b.appendChild(e); }
}
function setBox(id, text, cls, detail) { const b = $(id); say(b, text, detail); b.className = "status-box " + (cls || ""); }
function setMsg(id, text, cls, detail) { const b = $(id); say(b, text || "", text ? detail : null); b.hidden = !text; b.className = "msg " + (cls || ""); }
const fmtP = (p) => p.map((v) => v.toFixed(1)).join(", ") + " mm";

// What makes a reachable plan not executable now (the robot, a registration alert), in words
function planProblems(data) {
  const r = S.robot || {}, out = [];
  if (data.registration_alert) out.push("a newer registration scan failed (see Registration)");
  if (r.configured === false) out.push("no robot is configured on this server");
  else if (r.configured && !r.connected) out.push("the robot link is down (the robot's state is unknown)");
  else if (r.state === "latched") out.push("the robot reports a latched stop");
  else if (r.state === "fault") out.push(`the robot reports a fault${r.state_text ? ` (${r.state_text})` : ""}`);
  if (r.estop_latched) out.push("an emergency stop is latched");
  return out;
}

// Point and click: a needle the robot placed in this case (the displacement moves it)
const needlePlaced = (data) => !!(data.executed_plan || (data.position && data.position.ok));
const pacAvailable = (v) => !!v && v.case.phase === "planning" && needlePlaced(v.case.data || {});
// The needle's tip the latest control scan measured (kept by the server as `needle` once a displacement is planned from it)
function detectedTip() {
  const data = (S.view && S.view.case.data) || {}, ctl = data.control, n = data.needle;
  if (ctl && ctl.status === "ok" && ctl.tip_patient) return ctl;
  return n && n.tip_patient && isPac(data.plan) && S.view.case.phase === "planning" ? n : null;
}
const signed = (v, d = 1) => `${v >= 0 ? "+" : "−"}${Math.abs(v).toFixed(d)}`;
// Which joints a displacement moves (and the needle driver's new depth), in words
function jointChanges(p) {
  const d = p.displacement || {}, j = d.joint_change, out = [];
  if (j) {
    j.theta_deg.forEach((t, i) => { if (Math.abs(t) >= 0.05) out.push(`θ${i + 1} ${signed(t, 2)}°`); });
    if (Math.abs(j.extension_mm) >= 0.05) out.push(`extension ${signed(j.extension_mm, 2)} mm`);
  }
  if (d.from_depth_mm != null && Math.abs(p.insertion_depth_mm - d.from_depth_mm) >= 0.05)
    out.push(`needle depth ${d.from_depth_mm.toFixed(1)} → ${p.insertion_depth_mm.toFixed(1)} mm`);
  return (!j ? "Joint changes not known (the robot has not reported its joints)" + (out.length ? `; ${out.join(", ")}` : "")
    : out.length ? `Joints that move: ${out.join(", ")}` : "No joint moves") + ". ";
}
function displacementWords(p, data) {
  const d = p.displacement || {}, e = p.predicted_error || {}, b = d.delta_base_mm || [];
  const move = `Move the needle's tip ${d.distance_mm?.toFixed(1)} mm to the clicked target: in the robot's frame ` +
    `Δ = (${b.map((v) => signed(v)).join(", ")}) mm (x, y, z). `;
  const err = `Predicted error at the clicked target ${e.rms_mm?.toFixed(2)} mm RMS (95 %: ${e.bound_mm?.toFixed(2)} mm).`;
  if (p.status !== "ok") return [`Not reachable: ${sentence(p.reason || "no reason given")} ${move}Nothing will move: click another target.`, "bad"];
  const probs = planProblems(data), txt = `${move}${jointChanges(p)}${err} Displacement ${p.plan_id || "?"}.`;
  return [probs.length ? `Reachable, but ${probs.join("; ")}. ${txt}` : `Reachable. ${txt}`, probs.length ? "warn" : "good"];
}
function displacementTable(p) {
  const d = p.displacement || {}, j = d.joint_change, e = p.predicted_error || {}, row = (k, v) => `<tr><td>${k}</td><td>${v}</td></tr>`;
  return row("move, robot frame (x, y, z)", `${(d.delta_base_mm || []).map((v) => signed(v, 2)).join(", ")} mm`) +
    row("distance", `${d.distance_mm?.toFixed(2)} mm`) +
    (j ? j.theta_deg.map((t, i) => row(`θ${i + 1} change`, `${signed(t, 2)}°`)).join("") + row("extension change", `${signed(j.extension_mm, 2)} mm`)
      : row("joint changes", "not known")) +
    row("needle depth", `${d.from_depth_mm?.toFixed(1)} → ${p.insertion_depth_mm?.toFixed(1)} mm`) +
    (d.skin_shift_mm != null ? row("skin crossing shift", `${d.skin_shift_mm.toFixed(1)} mm (limit ${d.max_skin_shift_mm} mm)`) : "") +
    row("predicted error", `${e.rms_mm?.toFixed(2)} mm RMS · ${e.bound_mm?.toFixed(2)} mm (95 %)`) +
    row("reachable", p.status === "ok" ? "yes" : "no");
}

function renderCase() {
  const v = S.view;
  if (!v) { paintRobot(); renderMotion(); return; }
  const c = v.case, data = c.data || {};
  S.plan = data.plan || null;
  if (!S.pacDirty) S.pac = pacFromPlan(S.plan); // the clicks shown are the plan's, unless being changed
  // the patient, as the scanner named them (the Study UID only in the tooltip); an operator's label beside
  const pat = v.patient || {}, own = c.label && !c.label.startsWith("study ") ? ` · ${c.label}` : "";
  $("case-title").textContent = `${pat.name || "anonymous"} · ID ${pat.id || "—"} · case ${c.id}${own} · ${v.n_registered}/${v.n_instances} images processed`;
  $("case-title").title = c.study_uid ? `Study Instance UID ${c.study_uid}` : "no study yet";
  $("phase").textContent = c.phase.replace("_", " "); $("phase").dataset.phase = c.phase;
  // registration, and a failed newer registration scan
  const [t, cls] = words(data.registration); setBox("reg-status", t, cls);
  const reg = data.registration;
  $("reg-table").innerHTML = reg && reg.status === "ok" ? `<tr><th>predicted error at 80 mm</th><td>${reg.predicted_tre_mm} mm</td></tr>` : "";
  const alert = data.registration_alert;
  $("reg-alert").hidden = !alert;
  if (alert) {
    $("reg-alert-text").textContent = `A NEWER REGISTRATION SCAN FAILED (image #${instNo(alert.sop_instance_uid)}` +
      `${alert.ts ? `, ${new Date(alert.ts * 1000).toLocaleTimeString()}` : ""}): ${sentence(alert.reason || "no reason given")} ` +
      "Motion is blocked. The plan still uses the current registration above: keep it if neither the robot nor the " +
      "patient has moved, or send a new registration scan instead.";
  }
  // a better registration of the series (its joint one, or a better slice) offered while the
  // operator plans on the current one
  const offer = data.registration_offer;
  $("reg-offer").hidden = !offer;
  if (offer) {
    const was = `${reg && reg.predicted_tre_mm != null ? reg.predicted_tre_mm.toFixed(2) : "?"} mm`;
    const err = `predicted error 80 mm from the fiducial ${offer.predicted_tre_mm?.toFixed(2)} mm instead of ${was}`;
    $("reg-offer-text").textContent = (offer.joint
      ? `The whole series is now registered jointly (${offer.joint.n_slices} slices, ${err}). `
      : `A later slice of the series registers better (${offer.n_rods} rods, ${err}). `) +
      "Your plan uses the current registration and stays valid; using the new one voids it.";
    $("use-offer-btn").textContent = offer.joint ? "Use the joint registration (plan again)"
      : "Use the better slice's registration (plan again)";
  }
  // the picks and the plan
  const un = unplanned();
  for (const k of ["entry", "target"]) {
    $(`${k}-txt`).textContent = un ? (S.picks[k] ? fmtP(S.picks[k].patient) + " (not planned)" : "—")
      : S.plan ? fmtP(S.plan[`${k}_patient`]) + " (planned)" : "—";
  }
  // another window's unplanned picks block motion here too: this window can show the plan again and lift the block
  const elsewhere = !un && (v.motion?.blocked || []).some((b) => b.includes("being changed in a window"));
  $("discard-picks").hidden = !(S.plan && (un || elsewhere));
  $("discard-picks").textContent = elsewhere ? "Keep the current plan (discard the unplanned picks of the other window)"
    : "Show the plan (discard picks)";
  $("plan-btn").disabled = !(c.phase === "planning" && S.picks.entry && S.picks.target);
  $("undo-pick").disabled = !(unplanned() && S.undo.length); $("clear-picks").disabled = !unplanned();
  // point and click: the mode, the clicks, what the control scan offers
  const unP = unplannedPac();
  $("mode-pac").disabled = !(pacAvailable(v) || S.mode === "pac");
  for (const k of ["tip", "target"]) {
    const q = S.pac[k];
    $(`pac-${k}-txt`).textContent = q ? fmtP(q.patient) + (q.detected ? " (detected)" : "") + (unP ? " (not planned)" : " (planned)") : "—";
  }
  $("pac-detected-btn").disabled = !(c.phase === "planning" && detectedTip());
  $("pac-plan-btn").disabled = !(c.phase === "planning" && S.pac.tip && S.pac.target && unP);
  $("pac-hint").textContent = c.phase !== "planning" ? "Point and click is planned in the planning phase, after a control scan showed the needle."
    : !needlePlaced(data) ? "No needle placed by the robot in this case yet: plan and execute a trajectory first."
    : !S.pac.tip ? "Click the needle's tip on the image (or “Use detected tip”), then the new target."
    : !S.pac.target ? "Now click the new target on the image." : "";
  const ctlNow = data.control;
  $("pac-btn").hidden = !(c.phase === "control_scan" && ctlNow && ctlNow.status === "ok" && ctlNow.tip_patient && v.allowed.includes("replan"));
  $("pac-table").innerHTML = isPac(S.plan) && !unP ? displacementTable(S.plan) : "";
  if (un && unP) {
    setBox("plan-status", S.pac.tip && S.pac.target ? "The needle-tip and target clicks are not planned: press “Plan displacement”." +
      (S.plan ? ` Plan ${S.plan.plan_id || ""} is not shown and will not be executed; Move is disabled.` : "")
      : `Not planned: click the ${S.pac.tip ? "new target" : "needle's tip (or “Use detected tip”)"} on the image.` +
      (S.plan ? " Move is disabled until the clicks are planned." : ""), "warn");
  } else if (un) {
    setBox("plan-status", S.plan ? `The entry/target picks are not planned: press “Plan trajectory”. Plan ${S.plan.plan_id || ""} ` +
      "is not shown and will not be executed; Move is disabled." : S.picks.entry && S.picks.target
      ? "The picks are not planned yet: press “Plan trajectory”." : `Not planned: pick the ${S.picks.entry ? "target" : "entry point"} on the image.`, "warn");
  } else if (isPac(S.plan)) {
    const [txt, cls] = displacementWords(S.plan, data); setBox("plan-status", txt, cls);
  } else if (S.plan) {
    const p = S.plan, e = p.predicted_error || {};
    if (p.status === "ok") {
      const probs = planProblems(data);
      const txt = `Insertion depth ${p.insertion_depth_mm.toFixed(1)} mm; predicted error at target ${e.rms_mm?.toFixed(2)} mm RMS ` +
        `(95 %: ${e.bound_mm?.toFixed(2)} mm). Plan ${p.plan_id || "?"}.`;
      setBox("plan-status", probs.length ? `Reachable, but ${probs.join("; ")}. ${txt}` : `Reachable. ${txt}`, probs.length ? "warn" : "good");
    } else setBox("plan-status", `Not reachable: ${p.reason}` + (p.alternative ? ` — nearest reachable direction turns ${p.alternative.angle_from_requested_deg.toFixed(1)}°` : ""), "bad");
  } else setBox("plan-status", c.phase !== "planning" ? "—" : S.mode === "pac"
    ? "Point and click: click the needle's tip on the image (or “Use detected tip”), then the new target." : "Click an entry point and a target on the image.", "");
  const al = new Set(v.allowed);
  $("needle-in-btn").disabled = !al.has("begin_control");
  $("accept-btn").disabled = !al.has("accept");
  $("replan-btn").disabled = !al.has("replan");
  $("reset-btn").disabled = !al.has("reset");
  const ctl = data.control;
  if (ctl) setBox("control-status", ctl.status === "ok" ? (ctl.tip_error_mm != null
    ? `Needle tip ${ctl.tip_error_mm.toFixed(2)} mm from the ${isPac(data.plan) ? "clicked target" : "target"} (lateral ${ctl.lateral_error_mm.toFixed(2)} mm, depth ${ctl.depth_error_mm >= 0 ? "+" : ""}${ctl.depth_error_mm.toFixed(2)} mm, angle ${ctl.angle_deg.toFixed(1)}°).`
    : `Needle seen across the slice, ${ctl.lateral_error_mm.toFixed(2)} mm from the planned line (tip not visible).`) : `Needle not measured: ${ctl.reason}`,
    ctl.status === "ok" ? (ctl.tip_error_mm != null && ctl.tip_error_mm < 2 ? "good" : "warn") : "bad");
  else if (S.ctlFailure) setBox("control-status", `Control image #${S.ctlFailure.inst.instance_number ?? "?"}: needle not measured: ${S.ctlFailure.reason}`, "bad");
  else setBox("control-status", c.phase === "insertion" || c.phase === "control_scan" ? "Waiting for the control scan…" : "—", "");
  const done = v.n_registered, n = v.n_instances;
  $("progress").style.width = n ? `${(100 * done / n).toFixed(1)}%` : "0"; $("progress-text").textContent = n ? `${done}/${n} images registered` : "";
  paintRobot();
  renderMotion();
}

function paintRobot() {
  const st = S.robot || {};
  const ph = S.view ? S.view.case.phase : "";
  const down = st.configured && !st.connected;
  const attempts = st.reconnect_attempts != null ? ` (attempt ${st.reconnect_attempts})` : "";
  $("link").textContent = st.connected ? "robot connected" : down ? `robot link LOST — reconnecting${attempts}` : st.configured === false ? "no robot" : "robot: ?";
  $("link").className = "link" + (st.connected ? " ok" : down ? " lost" : "");
  document.body.dataset.robot = st.connected ? "connected" : down ? "lost" : "none";
  if (!st.estop_unacknowledged && S.estopMsg && S.estopMsg.includes("DID NOT ANSWER"))
    S.estopMsg = " (acknowledged by the robot when the link came back)"; // the warning was true then, not now
  if (ph === "emergency_stop") {
    setBox("robot-status", (st.estop_unacknowledged
      ? "EMERGENCY STOP pressed, NOT ACKNOWLEDGED by the robot: use the hardware stop. It is sent again first when the link is back."
      : "EMERGENCY STOP: robot halted and latched" + (S.estopMsg || "") + ".") +
      " Check the patient; Reset releases the robot and returns the case to where it was (a stopped move: to planning), nothing cleared; a plan must be confirmed again." +
      (down ? ` The robot link is lost: its state is unknown (reconnecting${attempts}).` : ""), "bad");
  } else if (st.configured === false) setBox("robot-status", "No robot is configured on this server (planning only).", "");
  else if (down) {
    setBox("robot-status", `Robot state UNKNOWN: the link to the robot is lost; the server reconnects by itself${attempts}. ` +
      "Its position and motion are not known." + (st.error ? ` (${st.error})` : ""), "bad");
  } else if (st.connected) {
    const state = st.state || "unknown", moving = st.moving === true || state === "moving";
    const latched = state === "latched" || st.estop_latched;
    const text = st.state_text || "", said = text.startsWith(state) ? text : text ? `${state} (${text})` : state;
    setBox("robot-status", `${moving ? "MOVING" : said} · connected` +
      (st.estop_latched ? " · emergency stop latched: release the robot" : state === "latched" ? " · latched stop: release the robot" : "") +
      (st.error ? ` · ${st.error}` : "") + (ph === "positioning" ? " · positioning…" : ""),
      latched || state === "fault" ? "bad" : moving ? "warn" : "");
  } else setBox("robot-status", "robot state not known yet", "");
  const j = st.connected && st.position_is_current !== false ? st.joints : null; // nothing shown as current while the link is down
  $("joints").innerHTML = j ? `<tr><th>joint</th><th>value</th></tr>` + j.theta_deg.map((t, i) => `<tr><td>θ${i + 1}</td><td>${t.toFixed(2)}°</td></tr>`).join("") +
    `<tr><td>extension</td><td>${j.extension_mm?.toFixed(2)} mm</td></tr><tr><td>needle depth</td><td>${j.needle_depth_mm?.toFixed(2)} mm</td></tr>` : "";
  $("release-btn").hidden = !(st.configured && (st.state === "latched" || st.estop_latched) && ph !== "emergency_stop");
}

// ------------------------------------------------------------------ the confirmation and Move

const stale = () => !!S.view && (S.view.motion?.epoch ?? 0) < S.voidEpoch; // a change was announced, the view is not reloaded yet

// Whether "I have checked the plan" can be ticked now: a reachable plan, drawn as it is on the server, in a fresh view
function tickable() {
  const v = S.view;
  return !!(v && v.case.phase === "planning" && S.plan && S.plan.status === "ok" && S.plan.digest &&
    v.motion && S.plan.digest === v.motion.digest && !unplanned() && !stale() && layer("plan"));
}

// Every reason why Move is disabled (empty: it can be pressed)
function moveBlockers() {
  const v = S.view;
  if (!v) return ["no case is open"];
  const m = v.motion || {}, out = [], r = S.robot || {};
  if (unplannedPac()) out.push("the needle-tip/target clicks are not planned: press “Plan displacement” (or show the plan again)");
  else if (unplanned()) out.push("the entry/target picks are not planned: press “Plan trajectory” (or show the plan again)");
  if (!layer("plan")) out.push("the plan layer is hidden: show it (“plan” above the image) to check the plan on the images");
  if (!S.wsOpen) out.push("live updates are disconnected (reconnecting): this window may not show the latest state");
  if (stale()) out.push("the view is reloading after a change");
  for (const b of m.blocked || []) out.push(b);
  // the robot's own pushes come faster than the view reloads
  if (r.configured && !r.connected && !out.some((b) => b.includes("link is down"))) out.push("the robot link is down: the robot's state is unknown (reconnecting)");
  if (r.connected && r.state === "latched" && !out.some((b) => b.includes("latched stop"))) out.push(`the robot reports a latched stop${r.state_text ? ` (${r.state_text})` : ""}: release the robot`);
  if (r.estop_latched && !out.some((b) => b.includes("emergency stop is latched"))) out.push("an emergency stop is latched: reset (or release the robot)");
  if (!S.tick) out.push("tick “I have checked the plan on the images” first");
  else if (!S.plan || S.tick.digest !== S.plan.digest || S.tick.digest !== m.digest) out.push("the confirmation was given on another plan: check the plan and tick again");
  else if (S.tick.epoch !== m.epoch) out.push("the confirmation was given before a change: tick again");
  if (!m.confirmable && !out.length) out.push("the server does not allow a move now");
  return out;
}

function renderMotion() {
  const cb = $("confirm-check"), ok = tickable();
  if (!ok && (cb.checked || S.tick)) { S.tick = null; cb.checked = false; }
  cb.disabled = !ok || S.moveInFlight;
  cb.checked = !!S.tick;
  const blockers = moveBlockers();
  $("move-btn").disabled = blockers.length > 0 || S.moveInFlight || !(S.view && S.view.motion && S.view.motion.confirmable);
  const ul = $("move-blocked"); ul.innerHTML = "";
  for (const b of blockers) { const li = document.createElement("li"), t = plain(b); li.textContent = t.text; if (t.detail) li.title = t.detail; ul.appendChild(li); }
  $("move-blocked-title").textContent = blockers.length ? "Move is disabled because:" :
    `Move sends the robot to ${isPac(S.plan) ? "displacement" : "plan"} ${S.plan ? S.plan.plan_id : "?"}.`;
  const n = S.voidNote;
  $("confirm-note").hidden = !n;
  if (n) $("confirm-note").textContent = `${n.withdrawn ? "Confirmation withdrawn" : "Changed"}: ${sentence(n.reasons.join("; then: "))}` +
    (n.withdrawn ? " Check the plan and tick again." : "");
}

// Untick: the confirmation no longer holds (why: `reason`)
function withdraw(reason) {
  const had = !!S.tick || $("confirm-check").checked;
  S.tick = null; $("confirm-check").checked = false;
  if (had || !S.voidNote) S.voidNote = { withdrawn: had, reasons: [reason] };
  else if (S.voidNote.reasons[S.voidNote.reasons.length - 1] !== reason) S.voidNote.reasons = [...S.voidNote.reasons, reason].slice(-3);
}

// "confirmations_void" for this case (any window, any cause): untick, say why, reload
function onVoid(msg) {
  S.voidEpoch = Math.max(S.voidEpoch, msg.epoch || 0);
  withdraw(msg.reason || "the case changed");
  // a window kept the current plan: unplanned picks here are discarded too, so that no screen calls dead a plan
  // that may now be executed
  if ((msg.reason || "").includes("unplanned picks were discarded") && unplanned() && !S.ownDiscard) {
    S.picksDirty = false; S.pacDirty = false; S.undo = [];
    setMsg("plan-msg", "Your unplanned picks were discarded in another window, which kept the current plan.", "warn");
    draw();
  }
  S.ownDiscard = false;
  renderCase(); scheduleRefresh();
}

// ------------------------------------------------------------------ history, refresh

function eventText(e) {
  const p = e.payload || {};
  switch (e.kind) {
    case "transition": return `${p.event}: ${p.from} → ${p.to}`;
    case "image_received": return `image #${p.instance_number ?? "?"}`;
    case "registration": {
      const why = p.status !== "ok" ? [...new Set((p.frames || []).map((f) => f.reason).filter(Boolean))].join("; ") : "";
      return `registration ${p.status}${why ? `: ${why}` : ""}`;
    }
    case "command_sent": return `→ robot ${p.command}`;
    case "robot_status": return `← robot ${p.command}: ${p.status}`;
    case "alarm": return `ALARM ${p.what}: ${p.why || ""}`;
    case "confirmations_void": return `confirmations void: ${p.reason}`;
    case "robot_link": return p.connected ? "robot link up" : `robot link down: ${p.error || ""}`;
    case "robot_released": return `robot released by ${p.by || "?"}`;
    default: return e.kind;
  }
}
async function refreshHistory() {
  if (!S.caseId) return;
  const evs = await api("GET", `/api/cases/${S.caseId}/events`);
  const ol = $("history"); ol.innerHTML = "";
  const first = Math.max(0, evs.length - 200);
  evs.slice(first).forEach((e, j) => { // numbered in the order they happened (1 = the first), newest on top
    const li = document.createElement("li"), p = e.payload || {}, t = plain(eventText(e));
    const n = document.createElement("span"); n.className = "n"; n.textContent = `${first + j + 1}.`;
    const txt = document.createElement("span"); txt.textContent = `${new Date(e.ts * 1000).toLocaleTimeString()} ${t.text}`;
    if (t.detail) txt.title = t.detail;
    li.append(n, txt); li.className = e.kind === "transition" ? p.event : e.kind;
    ol.prepend(li);
  });
}

const robotKey = (r) => r ? [r.configured, r.connected, r.state, r.estop_latched, r.estop_unacknowledged].join("|") : "";

async function refreshCase(jump) {
  const rseq = S.robotSeq; // a robot state pushed while the request was out is newer than the answer's: it stays
  if (!S.caseId) {
    const st = await api("GET", "/api/status");
    if (S.robotSeq === rseq) S.robot = st.robot || S.robot;
    S.robotKey = robotKey(S.robot);
    S.caseId = S.caseId || st.active_case;
    if (!S.caseId) { renderCase(); await refreshCases(); return; }
  }
  const cid = S.caseId, seq = ++S.caseSeq;
  const v = await api("GET", `/api/cases/${cid}`);
  if (seq !== S.caseSeq || cid !== S.caseId) return; // overtaken by a later refresh, or another case is open now
  S.view = v; if (S.robotSeq === rseq) S.robot = v.robot || S.robot;
  S.robotKey = robotKey(S.robot);
  const m = v.motion || {}, data = v.case.data || {};
  // a confirmation holds for one plan and one epoch: a change this window was not told about withdraws it too
  if (S.tick && (S.tick.epoch !== m.epoch || S.tick.digest !== m.digest)) withdraw(m.last_void_reason || "the plan or the case changed");
  const plan = data.plan || null;
  if (!S.picksDirty && plan) S.picks = { entry: { patient: plan.entry_patient }, target: { patient: plan.target_patient } };
  if (isPac(plan) && plan.digest !== S.seenPacDigest) { // a new displacement (this window's or another's): show it as one
    S.seenPacDigest = plan.digest;
    if (v.case.phase === "planning" && S.mode !== "pac" && !S.picksDirty) setMode("pac");
  } else if (S.mode === "pac" && !isPac(plan) && !S.pacDirty && !pacAvailable(v)) setMode("trajectory"); // e.g. reset after a stop
  const reg = data.registration, alert = data.registration_alert;
  const prevLen = S.series.length, prevUid = S.series[S.idx]?.sop_uid;
  S.series = sortedSeries(v.instances); renderSeriesSelect();
  let idx = S.series.findIndex((i) => i.sop_uid === prevUid), frame = S.wantFrame ?? S.frame;
  if (reg && reg.sop_instance_uid !== S.lastRegUid) { // a new registration: show its slice
    S.lastRegUid = reg.sop_instance_uid; idx = S.series.findIndex((i) => i.sop_uid === reg.sop_instance_uid);
    frame = reg.frame || 0;
  } else if (S.followLatest && S.series.length > prevLen && (!reg || v.case.phase !== "planning")) { idx = latestIdx(); frame = 0; }
  if (alert && alert.sop_instance_uid !== S.lastAlertUid) { // a newer registration scan failed: show that slice, with its own overlay
    S.lastAlertUid = alert.sop_instance_uid; idx = S.series.findIndex((i) => i.sop_uid === alert.sop_instance_uid); frame = 0;
  }
  const ctl = data.control;
  if (jump === "control" && ctl) { idx = S.series.findIndex((i) => i.sop_uid === ctl.sop_instance_uid); frame = ctl.frame || 0; }
  // images loaded before their registration (or control measurement) was done: fetch them again
  const processed = new Set(S.series.filter((i) => i.reg_status).map((i) => i.sop_uid));
  for (const [k, it] of [...S.cache]) if (processed.has(k.split("#")[0]) && !it.meta.registration && !it.meta.control && !it.meta.processing) S.cache.delete(k);
  // and those loaded while their result was provisional, now final
  const final = new Set(S.series.filter((i) => i.reg_status && !i.reg_provisional).map((i) => i.sop_uid));
  for (const [k, it] of [...S.cache]) if (final.has(k.split("#")[0]) && it.meta.registration?.provisional) S.cache.delete(k);
  for (const [k, m] of [...S.metas]) if (final.has(k) && m.registration?.provisional) S.metas.delete(k);
  renderCase();
  await showIndex(idx < 0 ? (S.series.length ? latestIdx() : 0) : idx, idx < 0 ? 0 : frame);
  refreshFailures(v).catch(console.error);
  refreshHistory().catch(console.error);
  refreshCases().catch(console.error);
}
function scheduleRefresh(jump) { clearTimeout(S.refreshTimer); S.refreshTimer = setTimeout(() => refreshCase(jump).catch(showErr), 150); }

// The reasons of the latest failures the panels mention (no usable registration yet, a control scan not measured)
async function refreshFailures(v) {
  const data = v.case.data || {}, last = (pred) => [...v.instances].reverse().find(pred);
  let rf = null, cf = null;
  if (!data.registration) {
    const i = last((i) => i.role === "registration" && i.reg_status);
    if (i && i.reg_status !== "ok") rf = { inst: i, reason: failureReason(await loadMeta(i.sop_uid)) };
  }
  if (!data.control && (v.case.phase === "insertion" || v.case.phase === "control_scan")) {
    const i = last((i) => i.role === "control" && i.reg_status);
    if (i) { const mt = await loadMeta(i.sop_uid); if (!mt.control || mt.control.status !== "ok") cf = { inst: i, reason: failureReason(mt) }; }
  }
  if (v !== S.view) return;
  const changed = JSON.stringify([rf, cf].map((f) => f && [f.inst.sop_uid, f.reason])) !==
    JSON.stringify([S.regFailure, S.ctlFailure].map((f) => f && [f.inst.sop_uid, f.reason]));
  S.regFailure = rf; S.ctlFailure = cf;
  if (changed) renderCase();
}

async function refreshCases() {
  const cs = await api("GET", "/api/cases");
  // a case that appeared since this window last looked, from the scanner (a new study): said, never switched to
  const known = S.knownCases;
  S.knownCases = new Set(cs.map((c) => c.id));
  const fresh = known ? cs.filter((c) => !known.has(c.id) && c.study_uid && c.id !== S.caseId) : [];
  if (fresh.length && S.caseId) {
    const c = fresh[0]; // newest first
    $("notice").dataset.caseId = c.id;
    $("notice-text").textContent = `New study from the scanner: case ${c.id} —`;
    $("notice").hidden = false;
  }
  if (!$("notice").hidden && $("notice").dataset.caseId === S.caseId) $("notice").hidden = true;
  const sel = $("case-select"); const cur = S.caseId; sel.innerHTML = "";
  for (const c of cs) { const o = document.createElement("option"); o.value = c.id; o.textContent = `${c.id} · ${c.phase}${c.closed ? " (closed)" : ""} · ${c.n_instances} img`; sel.appendChild(o); }
  if (cur) sel.value = cur;
}

function showErr(e, where = "plan-msg") { console.error(e); setMsg(where, "Error: " + e.message, "bad", e.detail); }

// ------------------------------------------------------------------ live updates

function renderRobot(r) {
  if (r) { S.robot = r; S.robotSeq++; } // newer than any view requested before: see refreshCase
  const k = robotKey(S.robot);
  renderCase();
  if (k !== S.robotKey) { S.robotKey = k; if (S.caseId) scheduleRefresh(); } // what blocks motion may have changed
}

function connectWs() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  // the token goes in the first message, never in the URL (browsers print URLs in their error messages)
  const ws = new WebSocket(`${proto}://${location.host}/ws`);
  S.ws = ws;
  ws.onopen = () => ws.send(JSON.stringify({ type: "auth", token: S.token }));
  // 1008: the server refused this window's token (the token dialog asks for it): retry less often
  ws.onclose = (e) => { S.wsOpen = false; document.body.dataset.ws = "closed"; renderCase(); setTimeout(connectWs, e.code === 1008 ? 5000 : 1000); };
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "hello") { // authenticated: live from here on; reload whatever was missed meanwhile
      S.wsOpen = true; document.body.dataset.ws = "open"; renderRobot(msg.robot); scheduleRefresh(); return;
    }
    if (msg.type === "robot") { renderRobot(msg); return; }
    if (msg.type === "case" && !S.caseId) S.caseId = msg.case_id;
    if (msg.case_id && msg.case_id !== S.caseId && msg.type !== "case") return;
    if (msg.type === "case" && msg.case_id !== S.caseId) { refreshCases(); return; }
    if (msg.type === "confirmations_void") { onVoid(msg); return; }
    scheduleRefresh(msg.type === "control" ? "control" : undefined);
  };
}
// without live updates (the WebSocket is down or refused), poll: the window never goes stale silently
setInterval(async () => {
  if (!S.token || S.wsOpen) return;
  let st;
  try { st = await api("GET", "/api/status"); } catch (e) { return; }
  renderRobot(st.robot);
  if (!S.caseId && st.active_case) S.caseId = st.active_case;
  refreshCases().catch(() => {});
  if (S.caseId) scheduleRefresh();
}, 2000);
// while the robot link is down, the server retries with backoff: show the attempts as they go
setInterval(async () => {
  const r = S.robot;
  if (!S.token || !r || !r.configured || r.connected) return;
  try { renderRobot((await api("GET", "/api/status")).robot); await refreshHistory(); } catch (e) { /* the server itself may be down: the WebSocket says so */ }
}, 1500);

// ------------------------------------------------------------------ interaction

let drag = null;
const tool = () => (document.querySelector("input[name=pick]:checked") || {}).value;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("mousedown", (e) => {
  const [x, y] = eventXY(e);
  drag = { x, y, b: e.button, moved: false, ww: S.ww, wl: S.wl, px: S.panX, py: S.panY, ruler: e.button === 0 && tool() === "measure" };
});
window.addEventListener("mouseup", (e) => {
  if (drag && drag.b === 0 && e.target === canvas) {
    if (drag.ruler) rulerUp(e, drag.moved); else if (!drag.moved) pick(e);
  }
  drag = null;
});
canvas.addEventListener("mousemove", (e) => {
  const it = current(), [x, y] = eventXY(e);
  if (it) probe(it, x, y);
  if (S.ruler && !S.ruler.fixed && it) { S.ruler.b = fromCanvas(x, y, it.meta); draw(); } // the ruler follows the mouse
  if (!drag) return;
  const dx = x - drag.x, dy = y - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
  if (!drag.moved) return;
  if (drag.ruler) { if (it && !S.ruler) rulerStart(it, drag.x, drag.y); }
  else if (drag.b === 2) setWL(drag.ww + dx * 4, drag.wl - dy * 2);
  else { S.panX = drag.px + dx; S.panY = drag.py + dy; draw(); }
});
canvas.addEventListener("mouseleave", () => { $("probe").textContent = ""; });
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (e.ctrlKey) { const [x, y] = eventXY(e); zoomAt(x, y, e.deltaY < 0 ? 1.15 : 1 / 1.15); }
  else step(e.deltaY > 0 ? 1 : -1);
}, { passive: false });
window.addEventListener("keydown", (e) => {
  if (e.target.matches && e.target.matches("input[type=number], input[type=text], input[type=password], textarea, select")) return;
  if (e.key === "ArrowUp") step(-1); if (e.key === "ArrowDown") step(1);
  if (e.key === "Escape") { e.preventDefault(); clearPending(); }
  if (e.key === "Delete" || e.key === "Backspace") { e.preventDefault(); undoLast(); }
});

// The HU probe: the value under the cursor, live (HU when the image says its values are HU)
function probe(it, x, y) {
  const [r, c] = fromCanvas(x, y, it.meta), ri = Math.round(r), ci = Math.round(c);
  if (!(ri >= 0 && ci >= 0 && ri < it.meta.rows && ci < it.meta.cols)) { $("probe").textContent = ""; return; }
  const v = it.px[ri * it.meta.cols + ci], p = rcToPatient(it.meta, ri, ci);
  $("probe").textContent = `${it.meta.is_hu ? `HU ${v.toFixed(0)}` : `value ${v.toFixed(0)} (not HU)`} · r ${ri} c ${ci}` +
    `\nLPS ${p.map((u) => u.toFixed(1)).join(", ")} mm`;
  S.probe = { row: ri, col: ci, value: v };
}

// The ruler: drag from one end to the other, or click both ends; Esc cancels the one being drawn
function rulerStart(it, x, y) {
  S.ruler = { uid: S.series[S.idx].sop_uid, frame: S.frame, a: fromCanvas(x, y, it.meta), b: null, fixed: false };
}
function rulerUp(e, dragged) {
  const it = current(); if (!it) return;
  const [x, y] = eventXY(e), rc = fromCanvas(x, y, it.meta);
  if (!S.ruler || S.ruler.uid !== S.series[S.idx].sop_uid || S.ruler.frame !== S.frame) {
    if (dragged) return; // a drag that began off the image
    rulerStart(it, x, y); S.ruler.b = rc; $("measure-info").textContent = "ruler: click the other end (Esc cancels)"; draw(); return;
  }
  S.ruler.b = rc;
  const m = { uid: S.ruler.uid, frame: S.ruler.frame, a: S.ruler.a, b: rc, mm: rulerMm(it.meta, S.ruler.a, rc) };
  S.ruler = null;
  if (m.mm > 0) S.measures.push(m);
  renderMeasures(); draw();
}
function renderMeasures() {
  const last = S.measures[S.measures.length - 1];
  $("measure-info").textContent = last ? `ruler: ${last.mm.toFixed(2)} mm` + (S.measures.length > 1 ? ` (${S.measures.length} rulers)` : "") : "";
  $("clear-measures").hidden = !S.measures.length;
}

// Esc: the ruler being drawn, else every unplanned pick or click (the plan, if any, is shown again)
function clearPending() {
  if (S.ruler) { S.ruler = null; renderMeasures(); draw(); return; }
  if (unplanned()) { S.undo = []; discardPicks(); setMsg("plan-msg", "Unplanned picks cleared.", ""); }
}
// Delete / Backspace: the last ruler (ruler tool), else the last unplanned pick or click is undone. A planned
// point is never removed: what the server planned stays until a new pick (which voids every confirmation).
function undoLast() {
  if (S.ruler) { S.ruler = null; renderMeasures(); draw(); return; }
  if (tool() === "measure" && S.measures.length) { S.measures.pop(); renderMeasures(); draw(); return; }
  const set = S.mode === "pac" ? "pac" : "picks", dirty = set === "pac" ? S.pacDirty : S.picksDirty;
  const i = S.undo.map((u) => u.set).lastIndexOf(set);
  if (!dirty || i < 0) { if (!unplanned()) setMsg("plan-msg", "Nothing to undo: the points shown are the plan (pick again to change it).", ""); return; }
  const u = S.undo.splice(i, 1)[0];
  if (!S.undo.some((x) => x.set === set)) { discardPicks(); setMsg("plan-msg", "Last pick undone: no unplanned pick left.", ""); return; }
  if (set === "pac") { S.pac = { ...S.pac, [u.k]: u.prev }; S.pacSeq = (S.pacSeq || 0) + 1; }
  else { S.picks = { ...S.picks, [u.k]: u.prev }; S.pickSeq = (S.pickSeq || 0) + 1; }
  changed(); // still unplanned: Move stays blocked in every window
  setMsg("plan-msg", `Last pick undone (${u.k}).`, "");
  renderCase(); draw();
}

function pick(e) {
  const it = current(); if (!it) return;
  const [r, c] = fromCanvas(...eventXY(e), it.meta);
  if (r < -0.5 || c < -0.5 || r > it.meta.rows - 0.5 || c > it.meta.cols - 0.5) return;
  const which = tool();
  if (which === "measure") return; // the ruler has its own clicks
  if (which === "pac-tip" || which === "pac-target") { // point and click: the needle's tip now, the new target
    if (!S.view || S.view.case.phase !== "planning") {
      setMsg("plan-msg", "Point and click: the clicks are made in planning, after a control scan showed the needle " +
        "(“Move the needle by point-and-click”).", "warn");
      return;
    }
    pacSet(which.slice(4), { sop_instance_uid: S.series[S.idx].sop_uid, frame: it.meta.frame, row: r, col: c, patient: rcToPatient(it.meta, r, c) });
    return;
  }
  if (which === "tip") { // manual check of the control scan: distance from the clicked tip to the planned target
    const p = rcToPatient(it.meta, r, c); S.manualTip = { row: r, col: c, uid: S.series[S.idx].sop_uid, frame: S.frame, patient: p };
    const tgt = S.plan ? S.plan.control_target_patient || S.plan.target_patient : S.picks.target && S.picks.target.patient;
    $("manual-tip").textContent = tgt ? `Needle tip you clicked: ${Math.hypot(...p.map((v, i) => v - tgt[i])).toFixed(2)} mm from the target.` : "No target planned yet.";
    draw(); return;
  }
  S.undo.push({ set: "picks", k: which, prev: S.picks[which] });
  S.picks[which] = { sop_instance_uid: S.series[S.idx].sop_uid, frame: it.meta.frame, row: r, col: c, patient: rcToPatient(it.meta, r, c) };
  S.pickSeq = (S.pickSeq || 0) + 1; // a plan request in flight knows whether it still plans what is shown
  if (which === "entry") document.querySelector("input[name=pick][value=target]").checked = true;
  S.picksDirty = true;
  changed();
  renderCase(); draw();
}

// A pick or a click changed: it is unplanned now, so Move is impossible until planned again, in this window
// and (POST /draft) in every other
function changed() {
  if (S.tick) withdraw("the entry or target was changed in a window and is not planned yet"); // the server's words for the draft
  if (S.plan && S.view && S.view.case.phase === "planning") {
    S.draftReq = api("POST", `/api/cases/${S.caseId}/draft`)
      .then((d) => { S.voidEpoch = Math.max(S.voidEpoch, d.epoch || 0); renderCase(); })
      .catch((err) => showErr(err));
  }
  setMsg("plan-msg", "");
}

// Point and click: the needle's tip (k = "tip") or the new target clicked; both there: ctbot plans the move at once
function pacSet(k, p) {
  S.undo.push({ set: "pac", k, prev: S.pac[k] });
  S.pac = { ...S.pac, [k]: p }; S.pacDirty = true;
  S.pacSeq = (S.pacSeq || 0) + 1; // a displacement request in flight knows whether it still plans what is shown
  if (k === "tip") document.querySelector("input[name=pick][value=pac-target]").checked = true;
  changed();
  renderCase(); draw();
  if (S.pac.tip && S.pac.target) planDisplacement();
}
const toPoint = (p) => p.sop_instance_uid ? { sop_instance_uid: p.sop_instance_uid, frame: p.frame, row: p.row, col: p.col } : { patient: p.patient };

// One request at a time, in the order clicked: the server's last plan is the last clicks
function planDisplacement() { S.pacReq = (S.pacReq || Promise.resolve()).then(planDisplacementNow); return S.pacReq; }
async function planDisplacementNow() {
  if (!(S.pac.tip && S.pac.target) || !S.pacDirty || !S.view || S.view.case.phase !== "planning") return;
  const seq = S.pacSeq || 0;
  setMsg("plan-msg", "");
  try {
    await S.draftReq; // the draft is told first: it must not reach the server after this plan
    const p = await api("POST", `/api/cases/${S.caseId}/displacement`, { tip: toPoint(S.pac.tip), target: toPoint(S.pac.target) });
    S.pacDirty = (S.pacSeq || 0) !== seq; // a click made while the request was in flight is not in this plan
    if (!S.pacDirty) S.undo = S.undo.filter((u) => u.set !== "pac"); // planned: nothing left to undo
    S.seenPacDigest = p.digest;
    if (S.view) S.view.case.data.plan = p; // the server's plan now; the view (its epoch, what blocks) reloads
    renderCase(); draw();
    await refreshCase();
  } catch (e) { // refused (a tip off the needle, the robot's pose unknown, ...): the clicks stay unplanned, nothing moves
    console.error(e);
    setMsg("plan-msg", `Displacement refused${e.status ? ` (${e.status})` : ""}: ${sentence(e.message)} Nothing will move; click again.`, "bad");
    renderCase();
  }
}

// The motion the clicks plan: "trajectory" (entry, target) or "pac" (point and click: the needle's tip, the new target)
function setMode(m) {
  S.mode = m;
  const pac = m === "pac";
  if (pac && !S.picksDirty && !S.plan) S.picks = { entry: null, target: null }; // e.g. after a replan: no plan, no picks to show
  for (const r of document.querySelectorAll("input[name=mode]")) r.checked = r.value === m;
  $("traj-ui").hidden = $("pick-traj").hidden = pac;
  $("pac-ui").hidden = $("pick-pac").hidden = !pac;
  document.querySelector(`input[name=pick][value=${pac ? (S.pacDirty && S.pac.tip ? "pac-target" : "pac-tip") : "entry"}]`).checked = true;
  renderCase(); draw();
}
// Show the control image the needle was measured on (and the detected tip's cross on it)
function showControl(ctl) {
  const i = S.series.findIndex((x) => x.sop_uid === ctl.sop_instance_uid);
  if (i >= 0) { S.followLatest = false; showIndex(i, ctl.frame || 0); }
}

// Window/level. A window below 1 is refused (it would invert or blank the image): 1 is used, and said.
// The preset shown is the one the values are, else "custom".
function setWL(ww, wl, { write = true } = {}) {
  let note = "";
  if (!Number.isFinite(ww) || ww < 1) { note = `Window ${Number.isFinite(ww) ? Math.round(ww) : "?"} refused: the window is at least 1 (never inverted); 1 is used.`; ww = 1; }
  if (!Number.isFinite(wl)) wl = S.wl;
  S.ww = ww; S.wl = wl;
  const m = $("wl-msg"); m.textContent = note; m.hidden = !note;
  if (write || note) { $("ww").value = Math.round(S.ww); if (write) $("wl").value = Math.round(S.wl); }
  const match = [...$("preset").options].find((o) => o.value.includes(",") && o.value === `${Math.round(S.ww)},${Math.round(S.wl)}`);
  $("preset").value = match ? match.value : "custom";
  draw();
}
$("ww").addEventListener("input", () => { if ($("ww").value !== "") setWL(+$("ww").value, S.wl, { write: false }); });
$("wl").addEventListener("input", () => { if ($("wl").value !== "") setWL(S.ww, +$("wl").value, { write: false }); });
$("ww").addEventListener("change", () => setWL($("ww").value === "" ? NaN : +$("ww").value, S.wl));
$("preset").addEventListener("change", () => { const v = $("preset").value; if (!v.includes(",")) return; setWL(...v.split(",").map(Number)); });
$("fit").addEventListener("click", () => { S.zoom = 1; S.panX = S.panY = 0; draw(); });
for (const k of ["spots", "plan", "needle", "measure"]) $(`layer-${k}`).addEventListener("change", () => { draw(); renderMotion(); });
$("series-select").addEventListener("change", () => {
  const i = S.series.findIndex((x) => (x.series_uid || "") === $("series-select").value);
  if (i >= 0) { S.followLatest = false; showIndex(i); }
});
$("clear-measures").addEventListener("click", () => { S.measures = []; S.ruler = null; renderMeasures(); draw(); });
$("undo-pick").addEventListener("click", undoLast);
$("clear-picks").addEventListener("click", clearPending);
$("notice-open").addEventListener("click", () => {
  const id = $("notice").dataset.caseId; $("notice").hidden = true;
  if (id) { S.caseId = id; resetCaseState(); scheduleRefresh(); }
});
$("notice-dismiss").addEventListener("click", () => { $("notice").hidden = true; });
$("slice").addEventListener("input", () => { S.followLatest = false; showIndex(+$("slice").value); });
$("prev").addEventListener("click", () => step(-1));
$("next").addEventListener("click", () => step(1));
$("confirm-check").addEventListener("change", () => {
  // the tick is bound to the plan shown and to the view's confirmation epoch
  if ($("confirm-check").checked && tickable()) {
    S.tick = { digest: S.plan.digest, epoch: S.view.motion.epoch }; S.voidNote = null; setMsg("move-msg", "");
  } else S.tick = null;
  renderMotion();
});
function resetCaseState() {
  S.series = []; S.lastRegUid = null; S.lastAlertUid = null; S.picks = { entry: null, target: null }; S.picksDirty = false;
  S.tick = null; S.voidEpoch = 0; S.voidNote = null; S.view = null; S.regFailure = S.ctlFailure = null;
  S.pac = { tip: null, target: null }; S.pacDirty = false; S.seenPacDigest = null; S.undo = []; S.ruler = null;
  S.measures = []; renderMeasures(); setMode("trajectory");
}
$("case-select").addEventListener("change", () => { S.caseId = $("case-select").value; resetCaseState(); scheduleRefresh(); });
$("new-case").addEventListener("click", async () => {
  try { const c = await api("POST", "/api/cases", { label: "" }); S.caseId = c.id; resetCaseState(); scheduleRefresh(); } catch (e) { showErr(e); }
});
$("export").addEventListener("click", async (e) => {
  e.preventDefault(); if (!S.caseId) return;
  let data;
  try { data = await api("GET", `/api/cases/${S.caseId}/export`); } catch (err) { showErr(err); return; }
  const a = document.createElement("a"); a.href = URL.createObjectURL(new Blob([JSON.stringify(data, null, 1)], { type: "application/json" }));
  a.download = `${S.caseId}.json`; a.click();
});

$("plan-btn").addEventListener("click", async () => {
  setMsg("plan-msg", "");
  const seq = S.pickSeq || 0;
  try {
    await S.draftReq; // the draft is told first: it must not reach the server after this plan
    const p = await api("POST", `/api/cases/${S.caseId}/plan`, { entry: toPoint(S.picks.entry), target: toPoint(S.picks.target) });
    // a pick made while the request was in flight is not in this plan: it stays shown, unplanned
    S.picksDirty = (S.pickSeq || 0) !== seq;
    if (!S.picksDirty) S.undo = S.undo.filter((u) => u.set !== "picks"); // planned: nothing left to undo
    if (S.view) S.view.case.data.plan = p; // the server's plan now; the view (its epoch, what blocks) reloads
    renderCase(); draw();
    await refreshCase();
  } catch (e) { showErr(e); }
});
$("discard-picks").addEventListener("click", discardPicks);
async function discardPicks() {
  // the picks are gone: the server lifts the case-wide block they put on motion (every window re-ticks)
  S.picksDirty = false; S.pacDirty = false; S.undo = [];
  if (!S.plan) { S.picks = { entry: null, target: null }; S.pac = { tip: null, target: null }; } // nothing was drafted
  else {
    S.ownDiscard = true;
    try { await api("POST", `/api/cases/${S.caseId}/draft?discard=true`); } catch (e) { showErr(e); }
  }
  scheduleRefresh(); renderCase(); draw();
}
for (const r of document.querySelectorAll("input[name=mode]")) {
  r.addEventListener("change", () => {
    if (!r.checked || r.value === S.mode) return;
    // the unplanned picks or clicks of the mode left are dropped, as “Show the plan (discard picks)” does
    if (unplanned()) { discardPicks(); setMsg("plan-msg", "The unplanned picks (or clicks) of the other mode were discarded.", "warn"); }
    setMode(r.value);
    const t = r.value === "pac" && detectedTip();
    if (t) showControl(t); // the needle is clicked where a scan shows it
  });
}
$("pac-plan-btn").addEventListener("click", planDisplacement);
$("pac-detected-btn").addEventListener("click", () => {
  const t = detectedTip(); if (!t) return;
  showControl(t); // the measured tip's cross, to check it before planning from it
  pacSet("tip", { patient: t.tip_patient, detected: true });
});
$("pac-btn").addEventListener("click", async () => {
  // the case goes back to planning (replan), this window to point and click on the control image
  setMsg("move-msg", "");
  const t = detectedTip();
  try { await api("POST", `/api/cases/${S.caseId}/event/replan`); } catch (e) { showErr(e, "move-msg"); return; }
  await refreshCase().catch(showErr);
  S.pac = { tip: null, target: null }; S.pacDirty = false;
  setMode("pac");
  if (t) showControl(t);
});
$("move-btn").addEventListener("click", async () => {
  const t = S.tick;
  if (!t || moveBlockers().length) return;
  S.moveInFlight = true; renderMotion();
  try {
    await api("POST", `/api/cases/${S.caseId}/confirm`, { digest: t.digest, epoch: t.epoch });
    S.tick = null; setMsg("move-msg", "");
  } catch (e) {
    withdraw(`the server refused the move: ${e.message}`);
    setMsg("move-msg", `Move refused${e.status ? ` (${e.status})` : ""}: ${e.message}`, "bad");
  } finally { S.moveInFlight = false; }
  await refreshCase().catch(showErr);
});
$("keep-reg-btn").addEventListener("click", async () => {
  const al = S.view && S.view.case.data.registration_alert;
  if (!al) return;
  setMsg("reg-msg", "");
  try { await api("POST", `/api/cases/${S.caseId}/keep-registration`, { sop_instance_uid: al.sop_instance_uid }); }
  catch (e) { showErr(e, "reg-msg"); }
  await refreshCase().catch(showErr);
});
$("use-offer-btn").addEventListener("click", async () => {
  if (!(S.view && S.view.case.data.registration_offer)) return;
  setMsg("reg-msg", "");
  try { await api("POST", `/api/cases/${S.caseId}/registration-offer`); }
  catch (e) { showErr(e, "reg-msg"); }
  await refreshCase().catch(showErr);
});
$("release-btn").addEventListener("click", async () => {
  setMsg("move-msg", "");
  try {
    const d = await api("POST", `/api/robot/release${S.caseId ? `?case_id=${S.caseId}` : ""}`);
    setMsg("move-msg", `Robot released${d.robot ? ` (robot answered: ${d.robot.status})` : ""}.`, "");
  } catch (e) { showErr(e, "move-msg"); }
  await refreshCase().catch(showErr);
});
for (const [btn, ev] of [["needle-in-btn", "begin_control"], ["accept-btn", "accept"], ["replan-btn", "replan"], ["reset-btn", "reset"]]) {
  $(btn).addEventListener("click", async () => {
    setMsg("move-msg", "");
    try { await api("POST", `/api/cases/${S.caseId}/event/${ev}`); } catch (e) { showErr(e, "move-msg"); }
    await refreshCase().catch(showErr);
  });
}
$("estop").addEventListener("click", async () => {
  // no confirmation, no token needed, never disabled: stop first, explain after
  try {
    // X-Ctbot-Estop: what another site's page cannot send (docs/safety.md, H29); the token is not needed
    const r = await fetch(`/api/estop${S.caseId ? `?case_id=${S.caseId}` : ""}`, { method: "POST", headers: { "X-Ctbot-Estop": "1", ...(S.token ? { "Authorization": "Bearer " + S.token } : {}) } });
    const d = await r.json();
    if (!r.ok) throw new Error(`the server refused it (${d.error || r.status})`);
    S.estopMsg = d.robot ? ` (robot answered: ${d.robot.status})` : d.robot_error ? ` — THE ROBOT DID NOT ANSWER: ${d.robot_error}; use the hardware stop` : "";
    setBox("robot-status", "EMERGENCY STOP sent" + S.estopMsg, "bad");
  } catch (e) { setBox("robot-status", "EMERGENCY STOP: request failed: " + e.message + " — use the hardware stop", "bad"); }
  scheduleRefresh();
});

function start() {
  if (!loadToken()) return;
  connectWs();
  refreshCase().catch(showErr);
}
start();

// test and automation hook: client (page) coordinates of image pixel (row, col) of the shown slice
window.ctbot = {
  state: S, view: V, draw,
  rcToClient(r, c) {
    const it = current(); if (!it) return null;
    const [x, y] = toCanvas(r, c, it.meta), rect = canvas.getBoundingClientRect();
    return [rect.left + x, rect.top + y];
  },
  // the label boxes last drawn, in client (page) px: [left, top, right, bottom], with their text
  labelBoxes() {
    const rect = canvas.getBoundingClientRect();
    return (S.placed || []).map((p) => ({ text: p.text, box: [p.box[0] + rect.left, p.box[1] + rect.top, p.box[2] + rect.left, p.box[3] + rect.top] }));
  },
  show: (i, frame = 0) => { S.followLatest = false; return showIndex(i, frame); },
  step,
  moveBlockers,
};
