// TriRod dashboard page: the one control surface. REST API + the state stream (server-sent
// events). SI units on the wire; degrees and millimetres only on screen.
"use strict";
const $ = (id) => document.getElementById(id);
const DEG = 180 / Math.PI;
const FOLLOW_AFTER_MS = 800;  // a control shows the commanded goal again this long after a person let go
let health = null;
let state = null;

function token() { return localStorage.getItem("trirod_token") || ""; }
function setToken(t) {
  localStorage.setItem("trirod_token", t);
  document.cookie = "trirod_token=" + encodeURIComponent(t) + "; path=/; SameSite=Strict";
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (token()) headers["Authorization"] = "Bearer " + token();
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    const err = new Error(data && typeof data.detail === "string" ? data.detail : r.statusText);
    err.status = r.status; err.body = data;  // e.g. nearest_m of a point out of reach
    throw err;
  }
  return data;
}

// Write to the page only what changed. A state message comes up to 20 times a second and most
// of it repeats; a write, even of the same text, costs a style pass, a layout and a paint, which
// on a tablet (or beside the server, composited in software) is CPU the estimates need.
function setText(el, v) { if (el.textContent !== v) el.textContent = v; }
function setProp(el, prop, v) { if (el[prop] !== v) el[prop] = v; }  // className, title, hidden, disabled, value
const styled = new WeakMap();  // element -> {property: value last written} (style reads come back normalised)
function setStyle(el, prop, v) {
  let m = styled.get(el);
  if (!m) { m = {}; styled.set(el, m); }
  if (m[prop] !== v) { m[prop] = v; el.style[prop] = v; }
}

const fmt = (a, k, n) => a.map((v) => (v * k).toFixed(n)).join(", ");
const pm = (a, s, k, n) => a.map((v, i) => (v * k).toFixed(n) + (s ? " ± " + (2 * s[i] * k).toFixed(n) : "")).join(", ");
const clock = (t) => new Date(t * 1000).toLocaleTimeString();

// ---------------------------------------------------------------- joints
// A slider moves only when its thumb is dragged sideways: a tap on the track does nothing, a
// mainly vertical swipe scrolls the page (touch-action: pan-y; the browser cancels our pointer).
class JointControl {
  constructor(i, root) {
    this.i = i;
    this.slider = root.querySelector(".slider");
    this.rail = root.querySelector(".rail");  // the thumb's centre travels on it (inset by half a thumb)
    this.thumb = root.querySelector(".thumb");
    this.band = root.querySelector(".band");
    this.goalMark = root.querySelector(".goal");
    this.box = root.querySelector("input");
    const label = root.querySelector("label");
    label.textContent = "q" + (i + 1);
    this.slider.id = "q" + i; this.box.id = "n" + i;
    label.htmlFor = this.box.id;  // the number box's visible label (the unit, deg, is in the card's title)
    this.box.setAttribute("aria-label", "joint " + (i + 1) + " [deg]");
    this.slider.setAttribute("aria-label", "joint " + (i + 1) + " [deg]");
    this.lo = 0; this.hi = 90; this.value = 0; this.touched = 0; this.drag = null;
    this.thumb.addEventListener("pointerdown", (e) => this.down(e));
    this.slider.addEventListener("pointermove", (e) => this.move(e));
    for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) this.slider.addEventListener(ev, (e) => this.up(e));
    this.slider.addEventListener("keydown", (e) => this.key(e));
    this.box.addEventListener("input", () => { this.touched = Date.now(); });
    this.box.addEventListener("change", () => {
      if (isStopped()) { jointMessage(STOPPED_TEXT); this.follow(true); return; }
      const v = parseFloat(this.box.value);
      if (!Number.isFinite(v)) { jointMessage("enter a number"); this.follow(true); return; }
      this.set(v); commandJoint(this.i, v);
    });
  }
  fraction(v) { return (v - this.lo) / (this.hi - this.lo); }
  set(v, always) {
    this.value = Math.min(this.hi, Math.max(this.lo, v));
    setStyle(this.thumb, "left", (100 * this.fraction(this.value)) + "%");
    const text = this.value.toFixed(1);
    if (this.slider.getAttribute("aria-valuenow") !== text) this.slider.setAttribute("aria-valuenow", text);
    if (always || document.activeElement !== this.box) setProp(this.box, "value", text);
  }
  down(e) {
    if (e.button !== undefined && e.button > 0) return;
    if (isStopped()) { jointMessage(STOPPED_TEXT); return; }  // stopped: no drag, no request
    this.drag = { id: e.pointerId, x0: e.clientX, y0: e.clientY, v0: this.value, decided: e.pointerType === "mouse" };
    this.slider.setPointerCapture(e.pointerId);
    this.touched = Date.now();
  }
  move(e) {
    const d = this.drag;
    if (!d || e.pointerId !== d.id) return;
    const dx = e.clientX - d.x0, dy = e.clientY - d.y0;
    if (!d.decided) {
      if (Math.hypot(dx, dy) < 8) return;
      if (Math.abs(dy) > Math.abs(dx)) { this.drag = null; return; }  // a scroll, not a drag
      d.decided = true;
    }
    e.preventDefault();
    const w = this.rail.getBoundingClientRect().width;
    this.set(d.v0 + dx / w * (this.hi - this.lo));
    this.touched = Date.now();
    commandJoint(this.i, this.value);
  }
  up(e) {
    if (this.drag && e.pointerId === this.drag.id) { this.drag = null; this.touched = Date.now(); }
  }
  key(e) {
    const step = { ArrowRight: 0.1, ArrowUp: 0.1, ArrowLeft: -0.1, ArrowDown: -0.1, PageUp: 1, PageDown: -1 }[e.key];
    if (step === undefined) return;
    e.preventDefault();
    if (isStopped()) { jointMessage(STOPPED_TEXT); return; }
    this.set(Math.round((this.value + step) * 10) / 10);
    this.touched = Date.now();
    commandJoint(this.i, this.value);
  }
  follow(now) {  // show the commanded goal unless a person is using this control
    if (!state) return;
    const busy = this.drag || document.activeElement === this.box || Date.now() - this.touched < FOLLOW_AFTER_MS;
    if (busy && !now) return;
    this.set(state.joints.commanded_deg[this.i], now);
  }
  showBand(band, goal) {
    const [a, b] = band;
    setStyle(this.band, "left", (100 * this.fraction(a)) + "%");
    setStyle(this.band, "width", (100 * (this.fraction(b) - this.fraction(a))) + "%");
    setProp(this.band, "title", `safe here: ${a.toFixed(1)} to ${b.toFixed(1)} deg`);
    setStyle(this.goalMark, "left", (100 * this.fraction(goal)) + "%");
  }
}
const joints = [];
for (let i = 0; i < 3; i++) {
  const row = $("joint-template").content.firstElementChild.cloneNode(true);
  $("joint-rows").appendChild(row);
  joints.push(new JointControl(i, row));
}
function jointMessage(text) { setText($("joint-msg"), text); }
const STOPPED_TEXT = "stopped: press Release stop (top right) to move the robot again";
function isStopped() { return !!state && state.mode === "stopped"; }
// The target and load boxes hold only what a person typed (emptied once it is sent); their
// placeholders show the state as it is now, not what it was when the page loaded.

// One command in flight; the latest wish waits. A command moves one joint from the goal the
// robot has accepted (not from what the other controls show), so a refused value is never sent again.
let inflight = false, wanted = null;
function commandJoint(i, v) {
  if (!state) return;
  if (isStopped()) { jointMessage(STOPPED_TEXT); return; }
  const base = wanted ? wanted.q : state.joints.commanded_deg.slice();
  base[i] = v;
  wanted = { q: base, i };
  if (!inflight) flush();
}
function flush() {
  if (!wanted) return;
  const { q, i } = wanted; wanted = null; inflight = true;
  api("PUT", "/api/joints", { q_deg: q })
    .then(() => jointMessage(""))
    .catch((e) => { jointMessage("refused: " + e.message); wanted = null; joints[i].touched = 0; joints[i].follow(true); })
    .finally(() => { inflight = false; flush(); });
}

// ---------------------------------------------------------------- the sphere (inverse kinematics)
function platformMessage(text, nearest_m) {  // a refusal that names a reachable point offers it, one tap to go
  $("platform-msg").textContent = text;
  const b = $("btn-nearest");
  b.hidden = !nearest_m;
  if (nearest_m) {
    b.textContent = `Go to the nearest point (${fmt(nearest_m, 1000, 1)}) mm`;
    b.onclick = () => { b.hidden = true; movePlatform(nearest_m.map((v) => v * 1000)); };
  }
}
function movePlatform(target_mm) {
  if (isStopped()) { platformMessage(STOPPED_TEXT); return; }
  const target_m = target_mm.map((v) => v / 1000);
  platformMessage("planning ...");
  api("PUT", "/api/platform", { target_m, path: "line" })
    .then((r) => { platformMessage(`moving to (${fmt(r.target_m, 1000, 1)}) mm, ${r.waypoints} checked steps`); })
    .catch((e) => { platformMessage("refused: " + e.message, e.body && e.body.nearest_m); });
}
for (const b of document.querySelectorAll(".jog button")) {
  b.addEventListener("click", () => {
    if (!state) return;
    const p = state.platform.position_m.map((v) => v * 1000);
    p[+b.dataset.axis] += (+b.dataset.sign) * parseFloat($("jog-step").value);
    movePlatform(p);
  });
}
const CORRECTED_TITLE = "close the loop: the cameras measure the sphere after each move and the goal is corrected";
const UNREGISTERED_NOTE = ". Camera poses not registered to the robot: the sphere lands 0.2 to 0.4 mm off " +
  "(0.03 mm once the cameras are calibrated with the board on its fixture, in the Calibration card)";
// Where an empty target box puts the sphere: for a camera-corrected Go the cameras' latest
// measurement while it is of the present pose (the loop then works in the cameras' frame), else
// where the model puts it at the present joints (an open-loop move works in the model's).
function targetBase(s) {
  const m = s && s.platform.measured;
  if (m && !m.stale && $("corrected").checked) return { mm: m.position_m.map((v) => v * 1000), what: "the cameras' measurement" };
  return { mm: s ? s.platform.position_m.map((v) => v * 1000) : [NaN, NaN, NaN], what: "where the model puts the sphere at the present joints" };
}
function showTargetBase(s) {
  const base = targetBase(s);
  ["tx", "ty", "tz"].forEach((id, k) => {
    setProp($(id), "placeholder", base.mm[k].toFixed(1));
    setProp($(id), "title", `target ${"xyz"[k]} [mm]; empty: ${base.what}`);
  });
}
$("corrected").addEventListener("change", () => showTargetBase(state));
$("btn-go").addEventListener("click", () => {
  const here = targetBase(state).mm;
  const p = ["tx", "ty", "tz"].map((id, k) => ($(id).value.trim() === "" ? here[k] : parseFloat($(id).value)));
  if (p.some((v) => !Number.isFinite(v))) { platformMessage("enter x, y and z in mm"); return; }
  if (isStopped()) { platformMessage(STOPPED_TEXT); return; }
  for (const id of ["tx", "ty", "tz"]) $(id).value = "";  // sent: the boxes show the state again
  if (!$("corrected").checked) { movePlatform(p); return; }
  api("POST", "/api/platform/corrected", { target_m: p.map((v) => v / 1000), tolerance_m: 0.0001 })
    .then((r) => {
      const caveat = state && !state.cameras.registered ? UNREGISTERED_NOTE : "";
      $("platform-msg").textContent = `positioning run ${r.id}: the cameras close the loop (see Estimation)${caveat}`;
    })
    .catch((e) => { $("platform-msg").textContent = "refused: " + e.message; });
});

// ---------------------------------------------------------------- stop, estimation, load
$("btn-stop").addEventListener("click", () => api("POST", "/api/stop", { reason: "STOP button (dashboard)" }).catch((e) => alert(e.message)));
$("btn-release").addEventListener("click", () => api("POST", "/api/stop/release").catch((e) => alert(e.message)));
function startRun(kind, extra) {
  const options = Object.assign($("track").checked && !extra ? { track: true } : {}, extra || {});
  if (kind === "force") options.tare = $("tare").checked;
  $("run-msg").textContent = "starting " + kind + " estimation ...";
  api("POST", "/api/estimations", { kind, options })
    .then((r) => { $("run-msg").textContent = kind + " run " + r.id + " queued"; refreshRuns(); })
    .catch((e) => { $("run-msg").textContent = "cannot start: " + e.message; });
}
$("btn-est-joints").addEventListener("click", () => startRun("joints"));
$("btn-set-ref").addEventListener("click", () => startRun("joints", { set_reference: true }));
$("btn-est-force").addEventListener("click", () => startRun("force"));
$("btn-cancel").addEventListener("click", async () => {  // the active run and every queued one: nothing starts after
  try {
    const queued = (await api("GET", "/api/estimations?status=queued&limit=50")).data;
    const ids = [...queued.map((r) => r.id), ...(state && state.active_run ? [state.active_run.id] : [])];
    await Promise.all(ids.map((id) => api("DELETE", "/api/estimations/" + id).catch(() => null)));
    $("run-msg").textContent = ids.length ? `cancelled ${ids.length} run${ids.length > 1 ? "s" : ""}` : "nothing to cancel";
    refreshRuns();
  } catch (e) { $("run-msg").textContent = e.message; }
});
$("token").addEventListener("change", () => {
  setToken($("token").value.trim());
  if (health && health.read_requires_token) location.reload();  // the streams start with the token
});
$("btn-sim").addEventListener("click", () => {
  const fz = parseFloat($("sim-fz").value);
  if (!Number.isFinite(fz)) { $("run-msg").textContent = "enter the simulated load fz in N"; return; }
  $("sim-fz").value = "";  // sent: the box shows the load in effect (its placeholder)
  api("PUT", "/api/simulation/load", { force_n: [0, 0, fz] })
    .then((r) => { $("run-msg").textContent = `simulated load now (${r.force_n.map((v) => v.toFixed(3)).join(", ")}) N`; })
    .catch((e) => { $("run-msg").textContent = "load refused: " + e.message; });
});

function describe(run) {
  let txt = `${clock(run.created_at)} ${run.kind}${run.options.set_reference ? " (reference)" : ""}: ${run.status}`;
  const r = run.result;
  const o = run.position_outcome;  // a positioning: where the cameras saw the sphere, and where the model put it
  if (o && o.error_m !== null) txt += `, the cameras measure ${(1000 * o.error_m).toFixed(3)} mm from the target` +
    (o.model_error_m !== null ? `, the model ${(1000 * o.model_error_m).toFixed(2)} mm` : "");
  if (r && r.force_n) txt += ` |F| ${r.force_norm_n.toFixed(3)} N` + (r.tared ? "" : " untared");
  else if (r && r.q_deg) txt += ` q ${r.q_deg.map((v) => v.toFixed(2)).join(", ")}°`;
  if (r && !r.reliable) txt += " (unreliable)";
  if (run.iterations > 1) txt += run.kind === "position" ? `, ${run.iterations} moves` : `, ${run.iterations} estimates`;
  if (run.message && run.status !== "done") txt += ` (${run.message})`;
  return txt;
}
async function refreshRuns() {
  try {
    const r = await api("GET", "/api/estimations?limit=6");
    $("runs").replaceChildren(...r.data.map((run) => { const li = document.createElement("li"); li.textContent = describe(run); return li; }));
  } catch (e) { /* the list is informative only */ }
}

// ---------------------------------------------------------------- state
let lastRunId = null, plotted = null;
function render(s) {
  state = s;
  document.dispatchEvent(new CustomEvent("trirod-state", { detail: s }));  // the other cards' modules (teleop.js)
  const stopped = s.mode === "stopped";
  const lost = !s.robot.connected;
  setText($("pill-mode"), stopped ? "STOPPED" : lost ? "bus lost" : (s.joints.moving ? "moving" : "ready"));
  setProp($("pill-mode"), "className", "pill " + (stopped || lost ? "bad" : "ok"));
  setProp($("pill-mode"), "title", stopped ? `${s.stop.reason} (${s.stop.source})` : (s.robot.fault || ""));
  setProp($("btn-release"), "hidden", !stopped);
  const stress = s.model.max_stress_pa === null ? "" : ` ${(s.model.max_stress_pa / 1e9).toFixed(2)} GPa`;
  setText($("pill-safe"), (s.model.safe ? "safe" : "NOT SAFE") + stress);
  setProp($("pill-safe"), "title", `max bending stress / limit (yield / safety factor): ${stress} / ${(s.model.safe_stress_pa / 1e9).toFixed(2)} GPa`);
  setProp($("pill-safe"), "className", "pill " + (s.model.safe ? "ok" : "bad"));
  setText($("pill-model"), s.robot.calibrated ? "calibrated" : "uncalibrated");
  setProp($("pill-model"), "className", "pill " + (s.robot.calibrated ? "ok" : "warn"));
  setText($("model-note"), s.robot.calibrated ? "" :
    "Model uncalibrated: absolute joints may be 1.5 deg off, untared forces tenths of a newton (tared ones stay " +
    "accurate). Calibrate it in the Calibration card.");
  setProp($("corrected").parentElement, "title", CORRECTED_TITLE + (s.cameras.registered ? "" : UNREGISTERED_NOTE));
  setText($("q-present"), fmt(s.joints.present_rad, DEG, 1) + " °");
  setProp($("q-stale"), "hidden", !s.joints.stale);
  renderSphere(s);
  showTargetBase(s);
  if (s.simulation) setProp($("sim-fz"), "placeholder", s.simulation.force_n[2].toFixed(3));
  document.body.classList.toggle("stopped", stopped);
  for (const el of document.querySelectorAll(".moves")) setProp(el, "disabled", stopped);
  setText($("stop-note"), stopped ? `${STOPPED_TEXT} (${s.stop.reason})` : "");
  setText($("s-stress"), s.model.max_stress_pa === null ? "model not solved" :
    `${(s.model.max_stress_pa / 1e9).toFixed(2)} / ${(s.model.safe_stress_pa / 1e9).toFixed(2)} GPa` + (s.model.stable === false ? " unstable" : ""));
  for (const j of joints) { j.follow(false); j.showBand(s.joints.safe_band_deg[j.i], s.joints.commanded_deg[j.i]); }
  renderEstimates(s);
  renderRun(s);
  if (s.message && s.message.startsWith("refused")) jointMessage(s.message);
  const noEst = !!s.estimators_unavailable;
  const tracking = !!(s.active_run && s.active_run.track);  // a run queued behind it would wait for Cancel, then start
  for (const id of ["btn-est-joints", "btn-set-ref", "btn-est-force"]) {
    setProp($(id), "disabled", noEst || stopped || tracking);
    setProp($(id), "title", tracking ? "a tracking run is active: Cancel it first" : stopped ? STOPPED_TEXT : "");
  }
  setText($("cam-msg"), s.cameras.unavailable || "");
  if (previewWorker && s.cameras.preview_seq !== previewSeq) {  // new previews: the worker fetches them now
    previewSeq = s.cameras.preview_seq;
    previewWorker.postMessage({ type: "seq", seq: previewSeq });
  }
}

// The sphere's two positions, named: the model's at the present joints (always) and the cameras'
// latest measurement (a camera-corrected Go's), with their difference while both are of this pose.
function renderSphere(s) {
  setText($("s-pos"), fmt(s.platform.position_m, 1000, 2) + " mm");
  const m = s.platform.measured;
  setText($("s-meas"), !m ? "not measured yet" :
    `${fmt(m.position_m, 1000, 2)} mm at ${clock(m.captured_at)}` + (m.stale ? " (stale: the robot moved since)" : ""));
  $("s-meas").classList.toggle("stale", !!(m && m.stale));
  const d = m && !m.stale && m.model_minus_measured_m;
  setProp($("row-diff"), "hidden", !d);
  if (d) setText($("s-diff"), `${(1000 * m.model_distance_m).toFixed(2)} mm (${fmt(d, 1000, 2)})`);
}

function renderEstimates(s) {
  const e = s.estimates;
  const qe = e.joints;
  setText($("s-qest"), qe ? pm(qe.q_rad, qe.q_std_rad, DEG, 2) + " °" + (qe.reliable ? "" : " (unreliable)") : "-");
  $("s-qest").classList.toggle("stale", !!(qe && e.joints_stale));
  setProp($("s-qest"), "title", qe && e.joints_stale ? "stale: the robot moved since these images" : (qe ? qe.message : ""));
  const fe = e.force;
  const pill = $("pill-force");
  if (fe) {
    const n = fe.force_norm_n;
    const sn = fe.force_std_n ? 2 * Math.sqrt(fe.force_n.reduce((a, v, i) => a + (v / Math.max(n, 1e-12) * fe.force_std_n[i]) ** 2, 0)) : null;
    setText(pill, `|F| ${n.toFixed(3)}` + (sn !== null ? ` ± ${sn.toFixed(3)}` : "") + " N");
    setProp(pill, "className", "pill " + (!fe.reliable ? "bad" : e.force_stale ? "stale" : "warn"));
    setProp(pill, "title", "the latest estimated force on the sphere, |F| ± 2 sigma" +
      (e.force_stale ? "; stale: the robot moved since these images" : "") + (fe.reliable ? "" : "; " + fe.message));
    setText($("s-force"), `(${pm(fe.force_n, fe.force_std_n, 1, 3)}) N` + (fe.tared ? `, tared on ${fe.reference_run_id}` : ", untared") +
      (fe.reliable ? "" : " (unreliable)"));
  } else { setText(pill, "no force estimate"); setProp(pill, "className", "pill"); setText($("s-force"), "-"); }
  $("s-force").classList.toggle("stale", !!(fe && e.force_stale));
  // what the images lacked that the estimates did without (the estimate used the rest)
  const notes = [...((qe && qe.notes) || []), ...((fe && fe.notes) || [])];
  setText($("s-notes"), notes.join("; "));
  setProp($("row-notes"), "hidden", !notes.length);  // the row only when there is something to say
  const ref = s.reference;
  setText($("s-ref"), ref ? `${ref.run_id}, ${clock(ref.captured_at)} at (${fmt(ref.q_rad, DEG, 2)})°` + (ref.stale ? " (the robot moved away: set a new one here)" : "") : "none: tared forces need one");
  $("s-ref").classList.toggle("stale", !!(ref && ref.stale));
  setText($("ref-warning"), ref && ref.load_warning ? "warning: " + ref.load_warning : "");
  if (fe && fe.reliable && fe.captured_at && plotted !== fe.captured_at) {
    plotted = fe.captured_at;
    plotBuf.push([fe.captured_at, ...fe.force_n, ...(fe.force_std_n || [0, 0, 0])]);
    if (plotBuf.length > 300) plotBuf.shift();
    drawPlot();
  }
}

function renderRun(s) {
  const run = s.active_run;
  setProp($("btn-cancel"), "disabled", !run);
  setProp($("run-progress"), "value", run ? run.progress : 0);
  for (const el of $("run-phase").children) setProp(el, "className", run && el.dataset.phase === run.phase ? "on" : "");
  if (run) {
    setText($("run-msg"), `${run.kind} (${run.method}): ${run.phase}` +
      (run.track ? `, ${run.iterations} estimates` + (run.rate_hz ? `, ${run.rate_hz.toFixed(1)} per s` : "") : ` ${(100 * run.progress).toFixed(0)} %`));
  } else if (lastRunId && s.message) { setText($("run-msg"), s.message); }
  if (lastRunId !== (run && run.id)) { lastRunId = run && run.id; refreshRuns(); }
}

const plotBuf = [];  // vision estimates: [t, fx, fy, fz, sx, sy, sz]
const streamBuf = { fused: [], currents: [] };  // the force stream, 10 per second
const streamNote = { fused: "", currents: "" };  // why the latest point of a source carries no force information
const PLOT_COLOURS = ["229,72,77", "48,164,108", "61,139,253"];  // fx, fy, fz
function plotted_points() {
  const src = $("plot-source").value;
  return src === "vision" ? plotBuf : streamBuf[src];
}
// The force plot: fx, fy, fz against time (seconds before the latest point) with their
// 2-sigma bands, a legend and a time axis. A source whose latest point carries no force
// information says so over the plot.
function drawPlot() {
  const c = $("force-plot"), g = c.getContext("2d");
  const dpr = window.devicePixelRatio || 1;
  const W = Math.max(200, c.clientWidth || 360), H = Math.max(90, c.clientHeight || 120);
  if (c.width !== Math.round(W * dpr) || c.height !== Math.round(H * dpr)) { c.width = Math.round(W * dpr); c.height = Math.round(H * dpr); }
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, W, H);
  const src = $("plot-source").value;
  const pts = plotted_points();
  const L = 44, R = 6, T = 18, B = 20;  // room for the value axis, the legend and the time axis
  g.font = "11px sans-serif"; g.textBaseline = "middle";
  // legend
  let lx = L;
  ["fx", "fy", "fz"].forEach((name, j) => {
    g.fillStyle = `rgb(${PLOT_COLOURS[j]})`; g.fillRect(lx, 5, 14, 3);
    g.fillStyle = "#c9ced6"; g.fillText(name, lx + 17, 7); lx += 42;
  });
  g.fillStyle = "rgba(154,161,173,0.35)"; g.fillRect(lx, 2, 14, 10);
  g.fillStyle = "#c9ced6"; g.fillText("± 2σ band [N]", lx + 17, 7);
  const note = src === "vision" ? "" : streamNote[src];
  if (pts.length < 1) {
    g.fillStyle = "#9aa1ad"; wrapText(g, note || "no data yet", 10, T + 14, W - 20, 14, 6);
    return;
  }
  const tEnd = pts[pts.length - 1][0];
  const span = Math.max(10, tEnd - pts[0][0]);
  let lo = -0.05, hi = 0.05;
  for (const p of pts) for (let j = 1; j <= 3; j++) { lo = Math.min(lo, p[j] - 2 * p[j + 3]); hi = Math.max(hi, p[j] + 2 * p[j + 3]); }
  const x = (t) => L + (W - L - R) * (1 - (tEnd - t) / span);
  const y = (v) => H - B - (H - T - B) * (v - lo) / (hi - lo);
  // axes: value (lo, 0, hi) and time (seconds before the latest point)
  g.strokeStyle = "#2f3540"; g.lineWidth = 1; g.fillStyle = "#9aa1ad"; g.textAlign = "right";
  for (const v of [lo, 0, hi]) {
    g.beginPath(); g.moveTo(L, y(v)); g.lineTo(W - R, y(v)); g.stroke();
    g.fillText(v.toFixed(Math.abs(hi - lo) < 0.5 ? 3 : 2), L - 4, y(v));
  }
  const step = [1, 2, 5, 10, 20, 30, 60, 120, 300].find((s) => span / s <= 6) || 600;
  g.textAlign = "center"; g.textBaseline = "top";
  for (let s = 0; s <= span + 1e-9; s += step) {
    const xs = x(tEnd - s);
    g.beginPath(); g.moveTo(xs, H - B); g.lineTo(xs, H - B + 4); g.stroke();
    g.fillText(s === 0 ? "now" : `-${s} s`, Math.min(W - R - 12, Math.max(L + 10, xs)), H - B + 5);
  }
  g.textAlign = "left"; g.textBaseline = "middle";
  PLOT_COLOURS.forEach((rgb, j) => {
    g.fillStyle = `rgba(${rgb},0.22)`; g.beginPath();  // the 2-sigma band
    pts.forEach((p, k) => { const v = y(p[j + 1] + 2 * p[j + 4]); if (k) g.lineTo(x(p[0]), v); else g.moveTo(x(p[0]), v); });
    for (let k = pts.length - 1; k >= 0; k--) g.lineTo(x(pts[k][0]), y(pts[k][j + 1] - 2 * pts[k][j + 4]));
    g.closePath(); g.fill();
    g.strokeStyle = `rgb(${rgb})`; g.lineWidth = 2; g.beginPath();
    pts.forEach((p, k) => { if (k) g.lineTo(x(p[0]), y(p[j + 1])); else g.moveTo(x(p[0]), y(p[j + 1])); });
    g.stroke();
  });
  if (note) { g.fillStyle = "#f5a524"; wrapText(g, note, L + 4, T + 8, W - L - R - 8, 13, 2); }
}
function wrapText(g, text, x, y, maxW, lineH, maxLines) {  // canvas text in lines of maxW px at most
  const words = text.split(" ");
  let line = "", n = 0;
  for (let k = 0; k < words.length; k++) {
    const next = line ? line + " " + words[k] : words[k];
    if (g.measureText(next).width > maxW && line) {
      if (n === maxLines - 1) { g.fillText(line + " …", x, y + n * lineH); return; }
      g.fillText(line, x, y + n * lineH); n++; line = words[k];
    } else line = next;
  }
  if (line) g.fillText(line, x, y + n * lineH);
}
$("plot-source").addEventListener("change", drawPlot);
// What the page says of the fused force: a number only where the band is narrower than the
// force (the stream's verdict, model.fusion.force_verdict); else "no force information", and
// the vision estimate it rests on when there is a recent one.
function forceNote(m) {
  const f = m.fused, n = Math.hypot(...f.force_n);
  const used = m.sources.length ? m.sources.join(" + ") : "no new measurement";
  const age = m.vision_age_s !== null ? `, vision ${m.vision_age_s.toFixed(1)} s old` : "";
  if (m.information.force) return `fused |F| ${n.toFixed(3)} N, (${pm(f.force_n, f.sd_n, 1, 3)}) N (${used}${age})`;
  const v = m.vision;
  const vis = v && v.accepted && v.age_s < 5 ? `; vision estimate (${pm(v.force_n, v.sd_n, 1, 3)}) N, ${v.age_s.toFixed(1)} s old` : "";
  return "no force information" + vis;
}
function connectForceStream() {  // vision, currents and their fusion (the haptic master's stream, decimated)
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  // the token, when one is needed, travels in the page's cookie (never in a URL)
  const ws = new WebSocket(`${proto}//${location.host}/api/force/ws?rate_hz=10`);
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    const t = m.wall_time || Date.now() / 1000;
    streamBuf.fused.push([t, ...m.fused.force_n, ...m.fused.sd_n]);
    streamNote.fused = m.information.force ? "" : "no force information";
    const cur = m.currents;
    if (cur && cur.informative) { streamBuf.currents.push([t, ...cur.force_n, ...cur.sd_n]); streamNote.currents = ""; }
    else streamNote.currents = "no force information: " + (cur ? cur.reason : "the model has no equilibrium here");
    for (const src of ["fused", "currents"]) if (streamBuf[src].length > 300) streamBuf[src].shift();
    setText($("fusion-note"), forceNote(m));
    setProp($("fusion-note"), "title", m.information.reason);
    $("fusion-note").classList.toggle("no-info", !m.information.force);
    const sm = m.servo_model;
    setText($("servo-note"), sm.calibrated ? `servo model calibrated (${sm.source})` : "servo model uncalibrated: currents not used");
    setProp($("servo-note"), "title", sm.calibrated ? "" : "the datasheet's servo constants: the currents carry no force " +
      "information at these loads (run trirod calibrate servos, then trirod serve --servo-calibration FILE)");
    setProp($("servo-note"), "className", "muted " + (sm.calibrated ? "" : "warn-text"));
    if ($("plot-source").value !== "vision") drawPlot();
  };
  ws.onclose = () => setTimeout(connectForceStream, 2000);
}
async function loadHistory() {  // the plot survives a reload: the server keeps the recent estimates
  try {
    const h = await api("GET", "/api/estimations/force-history");
    plotBuf.length = 0;
    for (const p of h.data) plotBuf.push([p.captured_at, ...p.force_n, ...p.force_std_n]);
    if (plotBuf.length) plotted = plotBuf[plotBuf.length - 1][0];
    drawPlot();
  } catch (e) { /* history is a convenience */ }
}

function connectStream() {
  const es = new EventSource("/api/state/stream?rate_hz=20&on_change=true");
  es.addEventListener("state", (ev) => render(JSON.parse(ev.data)));
  es.onerror = () => { $("pill-mode").textContent = "reconnecting"; $("pill-mode").className = "pill warn"; };
}

// ---------------------------------------------------------------- cameras
let previewWorker = null, previewSeq = null;
const previewAges = [];  // [s] how old each shown preview was when it appeared (read by the benchmark)
window.__previewAges = previewAges;
function startCameras(list) {
  const box = $("cams");
  box.replaceChildren();
  const worker = previewWorker = new Worker("/static/previews_worker.js");
  const caps = new Map();
  worker.onmessage = (ev) => {
    const m = ev.data, cap = caps.get(m.index);
    if (!cap) return;
    if (m.error) { cap.el.textContent = `${cap.cam.name}: ${m.error}`; return; }
    previewAges.push(m.age); if (previewAges.length > 500) previewAges.shift();
    cap.canvas.dataset.seq = m.seq;
    // when it was taken and how late it came on screen. A still scene makes no new previews: a
    // page opened on one shows the last, taken long before, and that delay says nothing of lag.
    const late = m.age <= 2 ? `, on screen ${Math.max(0, 1000 * m.age).toFixed(0)} ms later` : "";
    cap.el.textContent = `${cap.cam.name} (${cap.cam.width} x ${cap.cam.height}), taken ${clock(m.taken)}${late}`;
  };
  $("overlay").addEventListener("change", () => worker.postMessage({ type: "overlay", overlay: $("overlay").checked }));
  worker.postMessage({ type: "overlay", overlay: $("overlay").checked });
  for (const cam of list.data) {
    const fig = document.createElement("figure");
    const canvas = document.createElement("canvas");
    canvas.setAttribute("role", "img");
    canvas.setAttribute("aria-label", "camera " + cam.name);
    canvas.dataset.index = cam.index;
    const cap = document.createElement("figcaption");
    fig.append(canvas, cap); box.appendChild(fig);
    caps.set(cam.index, { cam, canvas, el: cap });
    const off = canvas.transferControlToOffscreen();
    worker.postMessage({ type: "camera", index: cam.index, url: cam.frame_url, canvas: off }, [off]);
  }
}

// ---------------------------------------------------------------- recording (an MCAP file per recording)
const RECORD_S = 1800;  // the page's recordings end after 30 min unless stopped (the API takes any length)
let recordingId = null, recPoll = null;
function showRecording(r) {
  const on = !!r && r.status === "recording";
  recordingId = on ? r.id : null;
  const b = $("btn-record");
  setProp(b, "className", on ? "secondary on" : "secondary");
  if (!on) {
    setText(b, "\u25CF Rec");
    if (r) setText($("run-msg"), `recording saved: ${r.file}, ${(r.bytes / 1e6).toFixed(1)} MB (${r.stop_reason})`);
    return;
  }
  const t = Math.round(r.elapsed_s), mb = (r.bytes / 1e6).toFixed(r.bytes < 1e7 ? 2 : 1);
  const dropped = Object.values(r.dropped || {}).reduce((a, v) => a + v, 0);
  setText(b, `\u25A0 ${Math.floor(t / 60)}:${String(t % 60).padStart(2, "0")} \u00B7 ${mb} MB`);
  setProp(b, "title", `recording ${r.file} (press to stop)` + (dropped ? `; ${dropped} items dropped` : ""));
}
async function pollRecording() {
  if (!recordingId) return;
  try {
    const r = await api("GET", "/api/recordings/" + recordingId);
    showRecording(r);
    if (r.status === "recording") recPoll = setTimeout(pollRecording, 1000);
  } catch (e) { setText($("run-msg"), "recording: " + e.message); }
}
$("btn-record").addEventListener("click", async () => {
  clearTimeout(recPoll);
  try {
    if (recordingId) { showRecording(await api("DELETE", "/api/recordings/" + recordingId)); return; }
    showRecording(await api("POST", "/api/recordings", { duration_s: RECORD_S }));
    recPoll = setTimeout(pollRecording, 1000);
  } catch (e) { setText($("run-msg"), "cannot record: " + e.message); }
});
async function loadRecordings() {  // a recording started elsewhere (another page, trirod record) shows here too
  try {
    const list = await api("GET", "/api/recordings");
    const running = list.data.find((r) => r.status === "recording");
    if (running) { showRecording(running); recPoll = setTimeout(pollRecording, 1000); }
  } catch (e) { /* recordings are optional */ }
}

// ---------------------------------------------------------------- replay (trirod replay FILE)
let seeking = false;
function showReplay(s) {
  $("replay-seek").max = s.duration_s.toFixed(2);
  if (!seeking) setProp($("replay-seek"), "value", s.position_s.toFixed(2));
  setText($("replay-pos"), `${s.position_s.toFixed(1)} / ${s.duration_s.toFixed(1)} s`);
  setText($("replay-play"), s.playing ? "\u275A\u275A" : "\u25B6");
  setProp($("replay-play"), "title", s.playing ? "pause" : "play");
}
function replayControl(body) { return api("PUT", "/api/replay", body).then(showReplay).catch((e) => setText($("replay-pos"), e.message)); }
function startReplay(file) {
  $("replay-bar").hidden = false;
  document.body.classList.add("replay");  // the header's second row
  document.querySelector("#bar .grow").hidden = true;  // the bar takes the header's free width
  setProp($("replay-file"), "title", `a replay of ${file}: nothing commands a robot`);
  // a replay commands no robot: its motion controls go
  for (const id of ["btn-stop", "btn-record", "sim-row"]) $(id).hidden = true;
  for (const el of document.querySelectorAll("#card-joints .joint, #card-joints .sub, #card-joints .jog, #card-joints .target")) el.hidden = true;
  setText($("joint-msg"), "a replay: the joints are those of the recording");
  $("replay-play").addEventListener("click", async () => {
    const s = await api("GET", "/api/replay");
    replayControl({ playing: !s.playing });
  });
  $("replay-seek").addEventListener("input", () => { seeking = true; });
  $("replay-seek").addEventListener("change", () => { seeking = false; replayControl({ position_s: parseFloat($("replay-seek").value) }); });
  $("replay-speed").addEventListener("change", () => replayControl({ speed: parseFloat($("replay-speed").value) }));
  const poll = () => api("GET", "/api/replay").then(showReplay).catch(() => {}).finally(() => setTimeout(poll, 250));
  poll();
}

async function main() {
  health = await api("GET", "/api/health");
  if (health.replay) startReplay(health.replay);
  if (health.auth_required) {
    $("token-box").hidden = false;
    $("token").value = token();
    if (token()) setToken(token());  // the cookie lets the streams and the 3-D view's WebSocket in
  }
  if (health.read_requires_token) {  // nothing can be read before the token is right
    try { await api("GET", "/api/state"); } catch (e) {
      $("pill-mode").textContent = token() ? "wrong token: enter the server's token" : "enter the server's token";
      $("pill-mode").className = "pill warn";
      $("token").focus();
      return;
    }
  }
  await loadHistory();
  connectStream();
  connectForceStream();
  try { startCameras(await api("GET", "/api/cameras")); } catch (e) { $("cam-msg").textContent = e.message; }
  refreshRuns();
  if (!health.replay) loadRecordings();
  const sim = await api("GET", "/api/simulation");
  if (sim.simulated && !health.replay) $("sim-row").hidden = false;  // its value follows the state (render)
}
main().catch((e) => { $("pill-mode").textContent = "error: " + e.message; $("pill-mode").className = "pill bad"; });
