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

async function api(method, path, body) {
  const r = await fetch(path, {
    method, headers: { "Authorization": "Bearer " + S.token, ...(body ? { "Content-Type": "application/json" } : {}) },
    body: body ? JSON.stringify(body) : undefined,
  });
  if (r.status === 401) { sessionStorage.removeItem("ctbot-token"); $("token-dialog").hidden = false; throw new Error("token refused"); }
  const ct = r.headers.get("content-type") || "";
  const data = ct.includes("json") ? await r.json() : await r.arrayBuffer();
  if (!r.ok) {
    const e = new Error((data && (data.error || JSON.stringify(data.detail))) || r.statusText);
    e.status = r.status; throw e;
  }
  return data;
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

function toCanvas(r, c, meta) { // image (row, col) -> canvas px
  const s = Math.min(canvas.width / meta.cols, canvas.height / meta.rows) * S.zoom;
  const ox = (canvas.width - meta.cols * s) / 2 + S.panX, oy = (canvas.height - meta.rows * s) / 2 + S.panY;
  return [ox + (c + 0.5) * s, oy + (r + 0.5) * s, s];
}
function fromCanvas(x, y, meta) {
  const s = Math.min(canvas.width / meta.cols, canvas.height / meta.rows) * S.zoom;
  const ox = (canvas.width - meta.cols * s) / 2 + S.panX, oy = (canvas.height - meta.rows * s) / 2 + S.panY;
  return [(y - oy) / s - 0.5, (x - ox) / s - 0.5];
}

function draw() {
  ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  S.drawn = { mode: null };
  const it = current();
  if (!it) return;
  const { meta, px } = it;
  if (off.width !== meta.cols || off.height !== meta.rows) { off.width = meta.cols; off.height = meta.rows; }
  const img = offCtx.createImageData(meta.cols, meta.rows), d = img.data;
  const lo = S.wl - S.ww / 2, k = 255 / Math.max(S.ww, 1e-6);
  for (let i = 0, j = 0; i < px.length; i++, j += 4) {
    let v = (px[i] - lo) * k; v = v < 0 ? 0 : v > 255 ? 255 : v;
    d[j] = d[j + 1] = d[j + 2] = v; d[j + 3] = 255;
  }
  offCtx.putImageData(img, 0, 0);
  const [x0, y0, s] = toCanvas(-0.5, -0.5, meta);
  ctx.imageSmoothingEnabled = s < 2;
  ctx.drawImage(off, x0, y0, meta.cols * s, meta.rows * s);
  if ($("show-overlay").checked) drawOverlay(meta, s);
}

function circle(x, y, r, color, width = 1.5) { ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.strokeStyle = color; ctx.lineWidth = width; ctx.stroke(); }
function cross(x, y, r, color) { ctx.beginPath(); ctx.moveTo(x - r, y); ctx.lineTo(x + r, y); ctx.moveTo(x, y - r); ctx.lineTo(x, y + r); ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.stroke(); }
function label(x, y, text, color) {
  ctx.font = "12px monospace"; x = Math.max(2, Math.min(x, canvas.width - ctx.measureText(text).width - 2)); // whole, on the canvas
  ctx.fillStyle = "#000"; ctx.fillText(text, x + 1, y + 1); ctx.fillStyle = color; ctx.fillText(text, x, y); }
function banner(lines, color) { // text on a dark band at the top of the image
  ctx.font = "13px sans-serif";
  const out = [];
  for (const line of lines) { // wrap to the canvas width
    let cur = "";
    for (const w of line.split(" ")) {
      if (cur && ctx.measureText(cur + " " + w).width > canvas.width - 16) { out.push(cur); cur = w; } else cur = cur ? cur + " " + w : w;
    }
    out.push(cur);
  }
  ctx.fillStyle = "rgba(0,0,0,.75)"; ctx.fillRect(0, 0, canvas.width, 8 + 17 * out.length);
  ctx.fillStyle = color; out.forEach((t, i) => ctx.fillText(t, 8, 20 + 17 * i));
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
  if (reg) { // this slice's own result, and nothing of another slice's registration
    for (const u of reg.unmatched_spots || []) { const [x, y] = toCanvas(u.row, u.col, meta); circle(x, y, R, "#ffd000"); }
    for (const p of reg.predicted || []) { if (!p.inside) continue; const [x, y] = toCanvas(p.row, p.col, meta); cross(x, y, R * 0.8, "#00e5ff"); }
    for (const m of reg.matches || []) {
      const [x, y] = toCanvas(m.row, m.col, meta); circle(x, y, R, "#39ff6a", 2);
      label(x + R + 2, y - 2, `${m.rod} ${(m.residual_mm * 1000).toFixed(0)}µm`, "#39ff6a");
    }
  }
  // the trajectory (or the point-and-click move): exactly the server's plan, or the unplanned picks, marked as such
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
    if (mode === "unplanned" && !pac) label((a[0] + b[0]) / 2 + 8, (a[1] + b[1]) / 2, "not planned", UNPLANNED);
  }
  // the clicked tip is named apart from the control scan's measured one (magenta "needle tip")
  const name = (k) => k === "tip" ? (S.pac.tip && S.pac.tip.detected ? "tip (detected)" : "tip (clicked)") : pac && k === "target" ? "new target" : k;
  for (const [k, rc, col] of proj) {
    const [x, y] = toCanvas(rc[0], rc[1], meta);
    circle(x, y, 7, col, 2.5);
    label(x + 9, y + 12, `${name(k)}${mode === "unplanned" ? " (not planned)" : ""}${Math.abs(rc[2]) > 1 ? ` (${rc[2].toFixed(1)} mm off slice)` : ""}`, col);
  }
  if (S.manualTip && S.manualTip.uid === S.series[S.idx].sop_uid && S.manualTip.frame === S.frame) { const [x, y] = toCanvas(S.manualTip.row, S.manualTip.col, meta); circle(x, y, 6, "#ffffff", 2); label(x + 8, y + 14, "your tip", "#ffffff"); }
  const ctl = meta.control;
  if (ctl && ctl.tip_rc && (ctl.frame ?? 0) === S.frame) { const [x, y] = toCanvas(ctl.tip_rc[0], ctl.tip_rc[1], meta); cross(x, y, 10, "#ff00ff"); label(x + 10, y - 8, "needle tip", "#ff00ff"); }
  // a failure is said on the image itself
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
  if (reg) what = reg.status === "ok" ? ` · ${reg.status}${reg.n_rods ? ` (${reg.n_rods} rods)` : ""}` : ` · ${reg.status}: ${reg.reason || "no reason given"}`;
  else if (ctl) what = ctl.status === "ok" ? " · needle measured" : ` · needle not measured: ${ctl.reason || "no reason given"}`;
  else if (m.processing && m.processing.status !== "ok") what = ` · ${m.processing.status}: ${failureReason(m)}`;
  else if (!inst.reg_status) what = " · registering…";
  $("slice-info").textContent = `${S.idx + 1}/${S.series.length} · #${inst.instance_number ?? "?"}` +
    (n > 1 ? ` · frame ${f + 1}/${n}` : "") + ` · ${inst.role}` + what;
  draw();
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
    return ["No registration scan yet. Send one from the scanner.", ""];
  }
  if (reg.status !== "ok") return [`Registration failed: ${reg.reason || "unknown reason"}`, "bad"];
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
function setBox(id, text, cls) { const b = $(id); b.textContent = text; b.className = "status-box " + (cls || ""); }
function setMsg(id, text, cls) { const b = $(id); b.textContent = text || ""; b.hidden = !text; b.className = "msg " + (cls || ""); }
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
  $("case-title").textContent = `${c.label || c.id} · ${v.n_registered}/${v.n_instances} images processed`;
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
  // a joint registration of the series offered while the operator plans on the current one
  const offer = data.registration_offer;
  $("reg-offer").hidden = !offer;
  if (offer) {
    $("reg-offer-text").textContent = `The whole series is now registered jointly (${offer.joint.n_slices} slices, ` +
      `predicted error 80 mm from the fiducial ${offer.predicted_tre_mm?.toFixed(2)} mm instead of ` +
      `${reg && reg.predicted_tre_mm != null ? reg.predicted_tre_mm.toFixed(2) : "?"} mm). Your plan uses the current ` +
      "registration and stays valid; using the joint one voids it.";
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
    v.motion && S.plan.digest === v.motion.digest && !unplanned() && !stale());
}

// Every reason why Move is disabled (empty: it can be pressed)
function moveBlockers() {
  const v = S.view;
  if (!v) return ["no case is open"];
  const m = v.motion || {}, out = [], r = S.robot || {};
  if (unplannedPac()) out.push("the needle-tip/target clicks are not planned: press “Plan displacement” (or show the plan again)");
  else if (unplanned()) out.push("the entry/target picks are not planned: press “Plan trajectory” (or show the plan again)");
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
  for (const b of blockers) { const li = document.createElement("li"); li.textContent = b; ul.appendChild(li); }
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
    S.picksDirty = false; S.pacDirty = false;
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
  for (const e of evs.slice(-200).reverse()) {
    const li = document.createElement("li");
    const p = e.payload || {};
    li.textContent = `${new Date(e.ts * 1000).toLocaleTimeString()} ${eventText(e)}`; li.className = e.kind === "transition" ? p.event : e.kind;
    ol.appendChild(li);
  }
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
  S.series = v.instances;
  let idx = S.series.findIndex((i) => i.sop_uid === prevUid), frame = S.wantFrame ?? S.frame;
  if (reg && reg.sop_instance_uid !== S.lastRegUid) { // a new registration: show its slice
    S.lastRegUid = reg.sop_instance_uid; idx = S.series.findIndex((i) => i.sop_uid === reg.sop_instance_uid);
    frame = reg.frame || 0;
  } else if (S.followLatest && S.series.length > prevLen && (!reg || v.case.phase !== "planning")) { idx = S.series.length - 1; frame = 0; }
  if (alert && alert.sop_instance_uid !== S.lastAlertUid) { // a newer registration scan failed: show that slice, with its own overlay
    S.lastAlertUid = alert.sop_instance_uid; idx = S.series.findIndex((i) => i.sop_uid === alert.sop_instance_uid); frame = 0;
  }
  const ctl = data.control;
  if (jump === "control" && ctl) { idx = S.series.findIndex((i) => i.sop_uid === ctl.sop_instance_uid); frame = ctl.frame || 0; }
  // images loaded before their registration (or control measurement) was done: fetch them again
  const processed = new Set(S.series.filter((i) => i.reg_status).map((i) => i.sop_uid));
  for (const [k, it] of [...S.cache]) if (processed.has(k.split("#")[0]) && !it.meta.registration && !it.meta.control && !it.meta.processing) S.cache.delete(k);
  renderCase();
  await showIndex(idx < 0 ? S.series.length - 1 : idx, idx < 0 ? 0 : frame);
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
  const sel = $("case-select"); const cur = S.caseId; sel.innerHTML = "";
  for (const c of cs) { const o = document.createElement("option"); o.value = c.id; o.textContent = `${c.id} · ${c.phase}${c.closed ? " (closed)" : ""} · ${c.n_instances} img`; sel.appendChild(o); }
  if (cur) sel.value = cur;
}

function showErr(e, where = "plan-msg") { console.error(e); setMsg(where, "Error: " + e.message, "bad"); }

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
  try { renderRobot((await api("GET", "/api/status")).robot); } catch (e) { /* the server itself may be down: the WebSocket says so */ }
}, 1500);

// ------------------------------------------------------------------ interaction

let drag = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("mousedown", (e) => { drag = { x: e.clientX, y: e.clientY, b: e.button, moved: false, ww: S.ww, wl: S.wl, px: S.panX, py: S.panY }; });
window.addEventListener("mouseup", (e) => {
  if (drag && !drag.moved && drag.b === 0 && e.target === canvas) pick(e);
  drag = null;
});
canvas.addEventListener("mousemove", (e) => {
  const it = current();
  const rect = canvas.getBoundingClientRect(), k = canvas.width / rect.width;
  if (it) {
    const [r, c] = fromCanvas((e.clientX - rect.left) * k, (e.clientY - rect.top) * k, it.meta);
    const ri = Math.round(r), ci = Math.round(c);
    if (ri >= 0 && ci >= 0 && ri < it.meta.rows && ci < it.meta.cols) {
      const p = rcToPatient(it.meta, r, c);
      $("cursor-info").textContent = `r ${r.toFixed(1)} c ${c.toFixed(1)} · ${it.px[ri * it.meta.cols + ci].toFixed(0)}${it.meta.is_hu ? " HU" : ""} · LPS ${p.map((v) => v.toFixed(1)).join(", ")} mm`;
    }
  }
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
  if (!drag.moved) return;
  if (drag.b === 2) { S.ww = Math.max(1, drag.ww + dx * 4); S.wl = drag.wl - dy * 2; $("ww").value = Math.round(S.ww); $("wl").value = Math.round(S.wl); }
  else { S.panX = drag.px + dx * k; S.panY = drag.py + dy * k; }
  draw();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (e.ctrlKey) { S.zoom = Math.max(0.25, Math.min(20, S.zoom * (e.deltaY < 0 ? 1.15 : 1 / 1.15))); draw(); }
  else step(e.deltaY > 0 ? 1 : -1);
}, { passive: false });
window.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT") return;
  if (e.key === "ArrowUp") step(-1); if (e.key === "ArrowDown") step(1);
});

function pick(e) {
  const it = current(); if (!it) return;
  const rect = canvas.getBoundingClientRect(), k = canvas.width / rect.width;
  const [r, c] = fromCanvas((e.clientX - rect.left) * k, (e.clientY - rect.top) * k, it.meta);
  if (r < -0.5 || c < -0.5 || r > it.meta.rows - 0.5 || c > it.meta.cols - 0.5) return;
  const which = document.querySelector("input[name=pick]:checked").value;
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

$("ww").addEventListener("input", () => { S.ww = +$("ww").value; draw(); });
$("wl").addEventListener("input", () => { S.wl = +$("wl").value; draw(); });
$("preset").addEventListener("change", () => { const v = $("preset").value; if (!v) return; [S.ww, S.wl] = v.split(",").map(Number); $("ww").value = S.ww; $("wl").value = S.wl; draw(); });
$("fit").addEventListener("click", () => { S.zoom = 1; S.panX = S.panY = 0; draw(); });
$("slice").addEventListener("input", () => { S.followLatest = false; showIndex(+$("slice").value); });
$("prev").addEventListener("click", () => step(-1));
$("next").addEventListener("click", () => step(1));
$("show-overlay").addEventListener("change", draw);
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
  S.pac = { tip: null, target: null }; S.pacDirty = false; S.seenPacDigest = null; setMode("trajectory");
}
$("case-select").addEventListener("change", () => { S.caseId = $("case-select").value; resetCaseState(); scheduleRefresh(); });
$("new-case").addEventListener("click", async () => {
  try { const c = await api("POST", "/api/cases", { label: "" }); S.caseId = c.id; resetCaseState(); scheduleRefresh(); } catch (e) { showErr(e); }
});
$("export").addEventListener("click", async (e) => {
  e.preventDefault(); if (!S.caseId) return;
  const data = await api("GET", `/api/cases/${S.caseId}/export`);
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
    if (S.view) S.view.case.data.plan = p; // the server's plan now; the view (its epoch, what blocks) reloads
    renderCase(); draw();
    await refreshCase();
  } catch (e) { showErr(e); }
});
$("discard-picks").addEventListener("click", discardPicks);
async function discardPicks() {
  // the picks are gone: the server lifts the case-wide block they put on motion (every window re-ticks)
  S.picksDirty = false; S.pacDirty = false;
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
  state: S,
  rcToClient(r, c) {
    const it = current(); if (!it) return null;
    const [x, y] = toCanvas(r, c, it.meta), rect = canvas.getBoundingClientRect(), k = rect.width / canvas.width;
    return [rect.left + x * k, rect.top + y * k];
  },
  show: (i, frame = 0) => { S.followLatest = false; return showIndex(i, frame); },
  step,
  moveBlockers,
};
