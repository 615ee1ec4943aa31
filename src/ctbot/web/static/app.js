// ctbot navigation GUI: a 2-D canvas slice viewer with overlays, the workflow panels and live updates.
// No build step, no dependency: see docs/server.md for why a plain canvas viewer was chosen.
"use strict";

const $ = (id) => document.getElementById(id);
const S = {
  token: null, caseId: null, view: null, series: [], idx: 0, frame: 0, cache: new Map(),
  ww: 2000, wl: 300, zoom: 1, panX: 0, panY: 0, picks: { entry: null, target: null },
  plan: null, robot: {}, ws: null, refreshTimer: null, followLatest: true, lastRegUid: null,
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
  if (!r.ok) throw new Error((data && (data.error || JSON.stringify(data.detail))) || r.statusText);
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
function label(x, y, text, color) { ctx.font = "12px monospace"; ctx.fillStyle = "#000"; ctx.fillText(text, x + 1, y + 1); ctx.fillStyle = color; ctx.fillText(text, x, y); }

function drawOverlay(meta, s) {
  const reg = meta.registration;
  const R = Math.max(6, 2.5 * s);
  if (reg) {
    for (const u of reg.unmatched_spots || []) { const [x, y] = toCanvas(u.row, u.col, meta); circle(x, y, R, "#ffd000"); }
    for (const p of reg.predicted || []) { if (!p.inside) continue; const [x, y] = toCanvas(p.row, p.col, meta); cross(x, y, R * 0.8, "#00e5ff"); }
    for (const m of reg.matches || []) {
      const [x, y] = toCanvas(m.row, m.col, meta); circle(x, y, R, "#39ff6a", 2);
      label(x + R + 2, y - 2, `${m.rod} ${(m.residual_mm * 1000).toFixed(0)}µm`, "#39ff6a");
    }
  }
  // planned line and picks, projected on this slice
  const plan = S.plan;
  const pts = [];
  if (plan && plan.entry_patient && !S.picksDirty) pts.push(["entry", plan.entry_patient, "#4da3ff"], ["target", plan.target_patient, "#ff4d4d"]);
  else for (const k of ["entry", "target"]) if (S.picks[k]) pts.push([k, S.picks[k].patient, k === "entry" ? "#4da3ff" : "#ff4d4d"]);
  const proj = pts.map(([k, p, col]) => [k, patientToRc(meta, p), col]);
  if (proj.length === 2) {
    const [a, b] = [toCanvas(proj[0][1][0], proj[0][1][1], meta), toCanvas(proj[1][1][0], proj[1][1][1], meta)];
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    ctx.setLineDash(Math.abs(proj[0][1][2]) > 1 || Math.abs(proj[1][1][2]) > 1 ? [6, 4] : []);
    ctx.strokeStyle = plan && plan.status === "ok" ? "#ff9d00" : "#ff4d4d"; ctx.lineWidth = 2; ctx.stroke(); ctx.setLineDash([]);
  }
  for (const [k, rc, col] of proj) {
    const [x, y] = toCanvas(rc[0], rc[1], meta);
    circle(x, y, 7, col, 2.5); label(x + 9, y + 12, `${k}${Math.abs(rc[2]) > 1 ? ` (${rc[2].toFixed(1)} mm off slice)` : ""}`, col);
  }
  if (S.manualTip && S.manualTip.uid === S.series[S.idx].sop_uid && S.manualTip.frame === S.frame) { const [x, y] = toCanvas(S.manualTip.row, S.manualTip.col, meta); circle(x, y, 6, "#ffffff", 2); label(x + 8, y + 14, "your tip", "#ffffff"); }
  const ctl = meta.control;
  if (ctl && ctl.tip_rc && (ctl.frame ?? 0) === S.frame) { const [x, y] = toCanvas(ctl.tip_rc[0], ctl.tip_rc[1], meta); cross(x, y, 10, "#ff00ff"); label(x + 10, y - 8, "needle tip", "#ff00ff"); }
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
  const reg = it.meta.registration, n = it.meta.n_frames || 1;
  $("slice-info").textContent = `${S.idx + 1}/${S.series.length} · #${inst.instance_number ?? "?"}` +
    (n > 1 ? ` · frame ${f + 1}/${n}` : "") + ` · ${inst.role}` +
    (reg ? ` · ${reg.status}${reg.n_rods ? ` (${reg.n_rods} rods)` : ""}` : inst.reg_status ? "" : " · registering…");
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

function words(reg) {
  if (!reg) return ["No registration scan yet. Send one from the scanner.", ""];
  if (reg.status !== "ok") return [`Registration failed: ${reg.reason || "unknown reason"}`, "bad"];
  const tre = reg.predicted_tre_mm;
  const q = tre == null ? "" : tre < 0.5 ? "excellent" : tre < 1.0 ? "good" : tre < 1.5 ? "acceptable" : "poor";
  return [`Robot registered: ${reg.n_rods} of ${reg.rods_expected ?? "?"} rods matched, residual ${(reg.rms_residual_mm ?? 0).toFixed(3)} mm ` +
    `(${(reg.rms_residual_px ?? 0).toFixed(2)} px). Predicted error 80 mm from the fiducial: ${tre?.toFixed(2)} mm — ${q} quality. ` +
    `From image #${(S.series.find((i) => i.sop_uid === reg.sop_instance_uid) || {}).instance_number ?? "?"}${reg.frame ? ` frame ${reg.frame}` : ""}.`, tre != null && tre < 1.5 ? "good" : "warn"];
}
function setBox(id, text, cls) { const b = $(id); b.textContent = text; b.className = "status-box " + (cls || ""); }

function renderCase() {
  const v = S.view; if (!v) return;
  const c = v.case, data = c.data || {};
  $("case-title").textContent = `${c.label || c.id} · ${v.n_registered}/${v.n_instances} images processed`;
  $("phase").textContent = c.phase.replace("_", " "); $("phase").dataset.phase = c.phase;
  const [t, cls] = words(data.registration); setBox("reg-status", t, cls);
  const reg = data.registration;
  $("reg-table").innerHTML = reg && reg.status === "ok" ? `<tr><th>predicted error at 80 mm</th><td>${reg.predicted_tre_mm} mm</td></tr>` : "";
  S.plan = data.plan || null;
  if (S.plan && !S.picksDirty) {
    $("entry-txt").textContent = S.plan.entry_patient.map((v) => v.toFixed(1)).join(", ") + " mm (planned)";
    $("target-txt").textContent = S.plan.target_patient.map((v) => v.toFixed(1)).join(", ") + " mm (planned)";
  }
  if (S.plan) {
    const e = S.plan.predicted_error || {};
    if (S.plan.status === "ok") setBox("plan-status", `Reachable. Insertion depth ${S.plan.insertion_depth_mm.toFixed(1)} mm; ` +
      `predicted error at target ${e.rms_mm?.toFixed(2)} mm RMS (95 %: ${e.bound_mm?.toFixed(2)} mm).`, "good");
    else setBox("plan-status", `Not reachable: ${S.plan.reason}` + (S.plan.alternative ? ` — nearest reachable direction turns ${S.plan.alternative.angle_from_requested_deg.toFixed(1)}°` : ""), "bad");
  } else setBox("plan-status", c.phase === "planning" ? "Click an entry point and a target on the image." : "—", "");
  const al = new Set(v.allowed);
  $("plan-btn").disabled = !(c.phase === "planning" && S.picks.entry && S.picks.target);
  $("move-btn").disabled = !(al.has("confirm_move") && S.plan && S.plan.status === "ok" && $("confirm-check").checked);
  $("needle-in-btn").disabled = !al.has("begin_control");
  $("accept-btn").disabled = !al.has("accept");
  $("replan-btn").disabled = !al.has("replan");
  $("reset-btn").disabled = !al.has("reset");
  const ctl = data.control;
  if (ctl) setBox("control-status", ctl.status === "ok" ? (ctl.tip_error_mm != null
    ? `Needle tip ${ctl.tip_error_mm.toFixed(2)} mm from the target (lateral ${ctl.lateral_error_mm.toFixed(2)} mm, depth ${ctl.depth_error_mm >= 0 ? "+" : ""}${ctl.depth_error_mm.toFixed(2)} mm, angle ${ctl.angle_deg.toFixed(1)}°).`
    : `Needle seen across the slice, ${ctl.lateral_error_mm.toFixed(2)} mm from the planned line (tip not visible).`) : `Needle not measured: ${ctl.reason}`,
    ctl.status === "ok" ? (ctl.tip_error_mm != null && ctl.tip_error_mm < 2 ? "good" : "warn") : "bad");
  else setBox("control-status", c.phase === "insertion" ? "Waiting for the control scan…" : "—", "");
  const done = v.n_registered, n = v.n_instances;
  $("progress").style.width = n ? `${(100 * done / n).toFixed(1)}%` : "0"; $("progress-text").textContent = n ? `${done}/${n} images registered` : "";
  renderRobot(v.robot);
}

function renderRobot(r) {
  S.robot = r || S.robot;
  const st = S.robot;
  $("link").textContent = st.connected ? "robot connected" : st.configured ? "robot not connected" : "no robot";
  $("link").className = "link" + (st.connected ? " ok" : "");
  const ph = S.view ? S.view.case.phase : "";
  if (ph === "emergency_stop") {
    setBox("robot-status", "EMERGENCY STOP: robot halted and latched" + (S.estopMsg || "") +
      ". Check the patient; Reset requires a new registration scan.", "bad");
  } else setBox("robot-status", `${st.moving ? "MOVING" : "idle"} · ${st.connected ? "connected" : "not connected"}` + (st.error ? ` · ${st.error}` : "") +
    (S.plan ? ` · plan ${S.plan.status === "ok" ? "reachable" : "NOT reachable"}` : "") + (ph === "positioning" ? " · positioning…" : ""),
    st.moving ? "warn" : st.error ? "bad" : "");
  const j = st.joints;
  $("joints").innerHTML = j ? `<tr><th>joint</th><th>value</th></tr>` + j.theta_deg.map((t, i) => `<tr><td>θ${i + 1}</td><td>${t.toFixed(2)}°</td></tr>`).join("") +
    `<tr><td>extension</td><td>${j.extension_mm?.toFixed(2)} mm</td></tr><tr><td>needle depth</td><td>${j.needle_depth_mm?.toFixed(2)} mm</td></tr>` : "";
}

async function refreshHistory() {
  if (!S.caseId) return;
  const evs = await api("GET", `/api/cases/${S.caseId}/events`);
  const ol = $("history"); ol.innerHTML = "";
  for (const e of evs.slice(-200).reverse()) {
    const li = document.createElement("li");
    const p = e.payload || {};
    const what = e.kind === "transition" ? `${p.event}: ${p.from} → ${p.to}` : e.kind === "image_received" ? `image #${p.instance_number ?? "?"}` :
      e.kind === "registration" ? `registration ${p.status}` : e.kind === "command_sent" ? `→ robot ${p.command}` :
      e.kind === "robot_status" ? `← robot ${p.command}: ${p.status}` : e.kind === "alarm" ? `ALARM ${p.what}: ${p.why || ""}` : e.kind;
    li.textContent = `${new Date(e.ts * 1000).toLocaleTimeString()} ${what}`; li.className = e.kind === "transition" ? p.event : e.kind;
    ol.appendChild(li);
  }
}

async function refreshCase(jump) {
  if (!S.caseId) {
    const st = await api("GET", "/api/status");
    S.caseId = st.active_case; renderRobot(st.robot);
    if (!S.caseId) { await refreshCases(); return; }
  }
  S.view = await api("GET", `/api/cases/${S.caseId}`);
  const reg = S.view.case.data.registration;
  const prevLen = S.series.length, prevUid = S.series[S.idx]?.sop_uid;
  S.series = S.view.instances;
  let idx = S.series.findIndex((i) => i.sop_uid === prevUid), frame = S.wantFrame ?? S.frame;
  if (reg && reg.sop_instance_uid !== S.lastRegUid) { // a new registration: show its slice
    S.lastRegUid = reg.sop_instance_uid; idx = S.series.findIndex((i) => i.sop_uid === reg.sop_instance_uid);
    frame = reg.frame || 0;
  } else if (S.followLatest && S.series.length > prevLen && (!reg || S.view.case.phase !== "planning")) { idx = S.series.length - 1; frame = 0; }
  const ctl = S.view.case.data.control;
  if (jump === "control" && ctl) { idx = S.series.findIndex((i) => i.sop_uid === ctl.sop_instance_uid); frame = ctl.frame || 0; }
  // images loaded before their registration (or control measurement) was done: fetch them again
  const processed = new Set(S.series.filter((i) => i.reg_status).map((i) => i.sop_uid));
  for (const [k, v] of [...S.cache]) if (processed.has(k.split("#")[0]) && !v.meta.registration && !v.meta.control) S.cache.delete(k);
  renderCase();
  await showIndex(idx < 0 ? S.series.length - 1 : idx, idx < 0 ? 0 : frame);
  refreshHistory();
  refreshCases();
}
function scheduleRefresh(jump) { clearTimeout(S.refreshTimer); S.refreshTimer = setTimeout(() => refreshCase(jump).catch(showErr), 150); }

async function refreshCases() {
  const cs = await api("GET", "/api/cases");
  const sel = $("case-select"); const cur = S.caseId; sel.innerHTML = "";
  for (const c of cs) { const o = document.createElement("option"); o.value = c.id; o.textContent = `${c.id} · ${c.phase}${c.closed ? " (closed)" : ""} · ${c.n_instances} img`; sel.appendChild(o); }
  if (cur) sel.value = cur;
}

function showErr(e) { console.error(e); const b = $("plan-status"); b.textContent = "Error: " + e.message; b.className = "status-box bad"; }

// ------------------------------------------------------------------ live updates

function connectWs() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(S.token)}`);
  S.ws = ws;
  ws.onopen = () => { document.body.dataset.ws = "open"; };
  ws.onclose = () => { document.body.dataset.ws = "closed"; setTimeout(connectWs, 1000); };
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "robot") { renderRobot(msg); return; }
    if (msg.type === "case" && !S.caseId) S.caseId = msg.case_id;
    if (msg.case_id && msg.case_id !== S.caseId && msg.type !== "case") return;
    if (msg.type === "case" && msg.case_id !== S.caseId) { refreshCases(); return; }
    scheduleRefresh(msg.type === "control" ? "control" : undefined);
  };
}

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
  if (which === "tip") { // manual check of the control scan: distance from the clicked tip to the planned target
    const p = rcToPatient(it.meta, r, c); S.manualTip = { row: r, col: c, uid: S.series[S.idx].sop_uid, frame: S.frame, patient: p };
    const tgt = S.plan ? S.plan.target_patient : S.picks.target && S.picks.target.patient;
    $("manual-tip").textContent = tgt ? `Needle tip you clicked: ${Math.hypot(...p.map((v, i) => v - tgt[i])).toFixed(2)} mm from the target.` : "No target planned yet.";
    draw(); return;
  }
  S.picks[which] = { sop_instance_uid: S.series[S.idx].sop_uid, frame: it.meta.frame, row: r, col: c, patient: rcToPatient(it.meta, r, c) };
  $(which + "-txt").textContent = S.picks[which].patient.map((v) => v.toFixed(1)).join(", ") + " mm";
  if (which === "entry") document.querySelector("input[name=pick][value=target]").checked = true;
  S.picksDirty = true; // show the picks, not the stored plan, until planned again
  renderCase(); draw();
}

$("ww").addEventListener("input", () => { S.ww = +$("ww").value; draw(); });
$("wl").addEventListener("input", () => { S.wl = +$("wl").value; draw(); });
$("preset").addEventListener("change", () => { const v = $("preset").value; if (!v) return; [S.ww, S.wl] = v.split(",").map(Number); $("ww").value = S.ww; $("wl").value = S.wl; draw(); });
$("fit").addEventListener("click", () => { S.zoom = 1; S.panX = S.panY = 0; draw(); });
$("slice").addEventListener("input", () => { S.followLatest = false; showIndex(+$("slice").value); });
$("prev").addEventListener("click", () => step(-1));
$("next").addEventListener("click", () => step(1));
$("show-overlay").addEventListener("change", draw);
$("confirm-check").addEventListener("change", renderCase);
$("case-select").addEventListener("change", () => { S.caseId = $("case-select").value; S.series = []; S.lastRegUid = null; S.picks = { entry: null, target: null }; scheduleRefresh(); });
$("new-case").addEventListener("click", async () => { const c = await api("POST", "/api/cases", { label: "" }); S.caseId = c.id; S.series = []; scheduleRefresh(); });
$("export").addEventListener("click", async (e) => {
  e.preventDefault(); if (!S.caseId) return;
  const data = await api("GET", `/api/cases/${S.caseId}/export`);
  const a = document.createElement("a"); a.href = URL.createObjectURL(new Blob([JSON.stringify(data, null, 1)], { type: "application/json" }));
  a.download = `${S.caseId}.json`; a.click();
});

$("plan-btn").addEventListener("click", async () => {
  const strip = (p) => ({ sop_instance_uid: p.sop_instance_uid, frame: p.frame, row: p.row, col: p.col });
  try {
    await api("POST", `/api/cases/${S.caseId}/plan`, { entry: strip(S.picks.entry), target: strip(S.picks.target) });
    S.picksDirty = false; $("confirm-check").checked = false; await refreshCase();
  } catch (e) { showErr(e); }
});
$("move-btn").addEventListener("click", async () => {
  if (!S.plan) return;
  $("move-btn").disabled = true;
  try { await api("POST", `/api/cases/${S.caseId}/confirm`, { plan_id: S.plan.plan_id }); $("confirm-check").checked = false; await refreshCase(); }
  catch (e) { showErr(e); }
});
for (const [btn, ev] of [["needle-in-btn", "begin_control"], ["accept-btn", "accept"], ["replan-btn", "replan"], ["reset-btn", "reset"]]) {
  $(btn).addEventListener("click", async () => { try { await api("POST", `/api/cases/${S.caseId}/event/${ev}`); await refreshCase(); } catch (e) { showErr(e); } });
}
$("estop").addEventListener("click", async () => {
  // no confirmation, no token needed: stop first, explain after
  try {
    const r = await fetch(`/api/estop${S.caseId ? `?case_id=${S.caseId}` : ""}`, { method: "POST", headers: S.token ? { "Authorization": "Bearer " + S.token } : {} });
    const d = await r.json();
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
};
