// TriRod dashboard: the "Calibration" card. Camera calibration with a printed board (a session:
// capture views, see the corners each camera found, calibrate, read the report, save or
// discard) and the model calibration run (poses, the known mass, fit, residuals, apply).
// Self-contained: its own small API helper (the same token as the rest of the page).
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const card = $("card-calibration");
  if (!card) return;
  const DEG = 180 / Math.PI;

  async function request(method, path, body) {
    const headers = { "Content-Type": "application/json" };
    const t = localStorage.getItem("trirod_token") || "";
    if (t) headers["Authorization"] = "Bearer " + t;
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    if (r.status === 404 && method === "GET") return null;  // no session / no run
    if (!r.ok) throw new Error(data && typeof data.detail === "string" ? data.detail : r.statusText);
    return data;
  }
  const el = (tag, props, ...kids) => {
    const e = document.createElement(tag);
    Object.assign(e, props || {});
    for (const k of kids) e.append(k);
    return e;
  };
  const f = (v, n) => (v === null || v === undefined ? "-" : v.toFixed(n));

  // ------------------------------------------------------------ the calibration in use
  // What the card says before anything is opened (and after a reload): which camera and model
  // calibration is in use, when it was made and the quality it reached.
  let inUse = null;
  const when = (t) => new Date(t * 1000).toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
  const made = (x) => (x.made_at ? `made ${when(x.made_at)}` : x.file_saved_at ? `file saved ${when(x.file_saved_at)} (when made: not recorded)` : "");
  function camerasText(c) {
    const rms = c.rms_px ? "reprojection RMS " + c.rms_px.map((v, k) => `${c.cameras[k] || k} ${f(v, 3)} px`).join(", ") : "";
    const what = {
      board: `calibrated with a printed board (${c.board || "board"}), on the reference fixture`,
      refined: "poses refined on the rods by a model calibration" + (c.run_id ? ` (run ${c.run_id})` : ""),
      nominal: "the nominal cameras (not calibrated)",
      file: "from a file that does not say how it was made",
    }[c.kind];
    const quality = [c.kind === "refined" && c.fit_rms_px !== null ? `fit RMS ${f(c.fit_rms_px, 3)} px` : "",
      rms ? (c.kind === "refined" ? "intrinsics' " : "") + rms : ""].filter(Boolean).join("; ");
    const reg = c.registered ? "registered to the robot's frame" :
      "not registered to the robot's frame (the sphere is measured 0.2 to 0.4 mm off; calibrate with the board on its fixture)";
    return [what, made(c), quality, reg, c.warnings.length ? "warnings: " + c.warnings.join("; ") : "", c.source]
      .filter(Boolean).join("\n");
  }
  function modelText(m) {
    if (!m.calibrated) return ["nominal parameters (design.md), not calibrated", m.source].join("\n");
    const res = m.joint_error_rms_deg_after !== null ?
      `joints error RMS ${f(m.joint_error_rms_deg_before, 3)}° before, ${f(m.joint_error_rms_deg_after, 3)}° after` +
      (m.held_out_error_max_deg_after !== null ? `; held-out pose ${f(m.held_out_error_max_deg_before, 3)}° before, ${f(m.held_out_error_max_deg_after, 3)}° after` : "") +
      (m.fit_rms_px !== null ? `; fit RMS ${f(m.fit_rms_px, 3)} px` : "") : "residuals: not recorded";
    const fit = `joint offsets ${m.joint_offsets_deg.map((v) => v.toFixed(3)).join(", ")}°, EI scale ${f(m.stiffness_scale, 4)}` +
      (m.stiffness_calibrated === false ? " (no load: unchanged)" : m.mass_g !== null ? ` (with ${m.mass_g} g)` : "");
    return ["calibrated" + (m.run_id ? ` by the model calibration run ${m.run_id}` : ""), made(m), res, fit, m.source]
      .filter(Boolean).join("\n");
  }
  function shortText(u) {
    const c = u.cameras, m = u.model;
    const cam = { board: "board-calibrated", refined: "poses refined on the rods", nominal: "nominal", file: "from a file" }[c.kind] +
      (c.made_at ? " " + when(c.made_at) : "") + (c.rms_px && c.rms_px.length ? `, RMS ${Math.max(...c.rms_px.map((v) => v || 0)).toFixed(2)} px` : "");
    const mod = !m.calibrated ? "nominal" : "calibrated" + (m.made_at ? " " + when(m.made_at) : "") +
      (m.joint_error_rms_deg_after !== null ? `, joints error ${f(m.joint_error_rms_deg_after, 2)}°` : "");
    return `in use: cameras ${cam}; model ${mod}`;
  }
  function renderInUse(u) {
    inUse = u;
    $("cal-in-use").replaceChildren(
      el("tr", {}, el("th", { textContent: "cameras" }), el("td", { textContent: camerasText(u.cameras) })),
      el("tr", {}, el("th", { textContent: "model" }), el("td", { textContent: modelText(u.model) })));
    summary();
  }
  function summary() {  // the card's line while it is collapsed: what runs, else what is in use
    const active = run && ["running", "waiting"].includes(run.status);
    const open = session && !["saved", "discarded"].includes(session.status);
    $("cal-summary").textContent = active ? `model: ${run.phase}` : open ? `cameras: ${session.views.length} views` :
      inUse ? shortText(inUse) : "";
  }

  // ------------------------------------------------------------ camera calibration session
  let session = null, busy = false;
  function camMessage(text) { $("cal-msg").textContent = text; }

  function renderSession(s) {
    session = s;
    const open = !!s && !["saved", "discarded"].includes(s.status);
    const working = busy || (s && ["capturing", "calibrating", "saving"].includes(s.status));
    $("cal-open").disabled = open || working;
    for (const id of ["cal-board", "cal-square", "cal-azimuth"]) $(id).disabled = open;
    $("cal-capture").disabled = !open || working;
    $("cal-run").disabled = !open || working || s.views.length < s.min_views || s.needs_reference;
    $("cal-save").disabled = !open || working || s.status !== "calibrated";
    $("cal-discard").disabled = !open;
    if (!s) { $("cal-views").replaceChildren(); $("cal-report").replaceChildren(); summary(); return; }
    if (!busy) camMessage(s.error ? s.error : s.message);
    const items = s.views.map((v) => {
      const cams = v.cameras.map((c) => el("figure", { className: c.found ? "ok" : "bad" },
        el("img", { src: c.preview_url, alt: `view ${v.name}, camera ${c.camera}`, loading: "lazy" }),
        el("figcaption", { textContent: `${c.camera}: ${c.corners} corners` + (c.found ? "" : ` (${c.message})`), title: c.message })));
      const remove = el("button", { className: "secondary", textContent: "Remove", disabled: !open || working });
      remove.dataset.view = v.id;
      remove.addEventListener("click", () => act(() => request("DELETE", `/api/calibration/camera/views/${v.id}`), "removing ..."));
      return el("li", { className: "cal-view" },
        el("div", { className: "cal-view-head" }, el("strong", { textContent: `view ${v.name}` + (v.reference ? " (reference, on the fixture)" : "") }), remove),
        el("div", { className: "cal-view-cams" }, ...cams));
    });
    $("cal-views").replaceChildren(...items);
    $("cal-report").replaceChildren(...(s.report ? renderReport(s) : []));
    summary();
  }

  function table(head, rows) {
    return el("table", {}, el("tr", {}, ...head.map((h) => el("th", { textContent: h }))),
      ...rows.map((r) => el("tr", {}, ...r.map((c) => el("td", { textContent: c })))));
  }

  function renderReport(s) {
    const r = s.report;
    const out = [el("h4", { textContent: `Report: RMS ${f(r.rms_px, 3)} px over every corner` })];
    out.push(table(["camera", "RMS px", "views used", "coverage", "reference"],
      r.cameras.map((c) => [c.name, f(c.rms_px, 3), `${c.views_used} / ${c.views.length}`, `${(100 * c.coverage).toFixed(0)} %`,
        c.reference.seen ? `seen at ${f(c.reference.obliquity_deg, 0)}°, ${f(c.reference.rms_px, 3)} px` : c.reference.message])));
    const perView = [];
    for (const c of r.cameras) for (const v of c.views) perView.push([c.name, v.name, v.used ? f(v.rms_px, 3) : "-", v.used ? `${v.corners}` + (v.corners_rejected ? ` (${v.corners_rejected} left out)` : "") : `left out: ${v.reason}`]);
    const details = el("details", {}, el("summary", { textContent: "RMS per view, views left out" }), table(["camera", "view", "RMS px", "corners"], perView));
    out.push(details);
    if (r.stereo.length) {
      out.push(table(["pair", "shared views", "baseline", "epipolar RMS", "stereo vs final"],
        r.stereo.map((p) => [`${p.first}-${p.second}`, `${p.shared_views}`, `${f(p.baseline_mm, 2)} mm`, `${f(p.epipolar_rms_px, 3)} px`,
          `${f(p.vs_final_rotation_deg, 3)}°, ${f(p.vs_final_translation_mm, 2)} mm`])));
    }
    if (s.changes) {
      out.push(table(["against the cameras in use", "focal", "centre moved", "turned"],
        s.changes.map((c) => [c.camera, `${c.focal_change_percent >= 0 ? "+" : ""}${f(c.focal_change_percent, 3)} %`, `${f(c.centre_moved_mm, 2)} mm`, `${f(c.rotation_deg, 3)}°`])));
    }
    if (r.warnings.length) out.push(el("ul", { className: "cal-warnings" }, ...r.warnings.map((w) => el("li", { textContent: w }))));
    return out;
  }

  async function act(fn, doing) {
    busy = true;
    camMessage(doing);
    renderSession(session);
    try {
      const s = await fn();
      busy = false;
      renderSession(s && s.status && !["saved", "discarded"].includes(s.status) ? s : null);
      if (s && s.status === "saved") { camMessage("saved: the new camera calibration is in use"); refresh(); }
      else if (s && s.status === "discarded") camMessage("discarded: nothing changed");
    } catch (e) {
      busy = false;
      renderSession(session);
      camMessage(e.message);
      refresh();
    }
  }

  function boardSpec() {
    const square_m = parseFloat($("cal-square").value) / 1000;
    const type = $("cal-board").value;
    const board = { type, cols: 9, rows: 6 };
    if (Number.isFinite(square_m)) board.square_m = square_m;
    const az = parseFloat($("cal-azimuth").value);
    return { board, fixture: { azimuth_rad: Number.isFinite(az) ? az / DEG : 0 } };
  }
  $("cal-open").addEventListener("click", () => act(() => request("POST", "/api/calibration/camera", boardSpec()), "opening a session ..."));
  $("cal-capture").addEventListener("click", () => act(() => request("POST", "/api/calibration/camera/views"),
    session && session.needs_reference ? "capturing the reference view ..." : "capturing: hold the board still ..."));
  $("cal-run").addEventListener("click", () => act(() => request("POST", "/api/calibration/camera/calibrate"), "calibrating ..."));
  $("cal-save").addEventListener("click", () => act(() => request("POST", "/api/calibration/camera/save"), "saving ..."));
  $("cal-discard").addEventListener("click", () => act(() => request("DELETE", "/api/calibration/camera"), "discarding ..."));

  // ------------------------------------------------------------ model calibration run
  let run = null;
  function renderRun(r) {
    run = r;
    const active = !!r && ["running", "waiting"].includes(r.status);
    const fitted = !!r && r.status === "fitted";
    $("mcal-start").disabled = active || fitted || (session && !["saved", "discarded"].includes(session.status));
    $("mcal-apply").disabled = !fitted;
    $("mcal-discard").disabled = !(active || fitted || (r && r.status === "failed"));
    $("mcal-discard").textContent = active ? "Cancel" : "Discard";
    const wait = r && r.status === "waiting" && r.waiting_for;
    $("mcal-hung").hidden = !(wait && wait.action === "hang");
    $("mcal-removed").hidden = !(wait && wait.action === "remove");
    $("mcal-progress").value = r ? r.progress : 0;
    $("mcal-msg").textContent = r ? (r.error ? "failed: " + r.error : r.message) : "";
    $("mcal-result").replaceChildren(...(r && r.result ? renderResult(r.result) : []));
    summary();
  }
  function renderResult(res) {
    const out = [el("h4", { textContent: "Residuals before (model in use) and after (calibrated)" })];
    out.push(table(["", "before", "after"], [
      ["joints error RMS, fitted poses", `${f(res.joint_error_rms_deg_before, 3)}°`, `${f(res.joint_error_rms_deg_after, 3)}°`],
      ["joints error max, held-out pose", res.held_out_error_max_deg_before === null ? "-" : `${f(res.held_out_error_max_deg_before, 3)}°`,
        res.held_out_error_max_deg_after === null ? "-" : `${f(res.held_out_error_max_deg_after, 3)}°`],
      ["joints estimate RMS", `${f(res.rms_px_before, 3)} px`, `${f(res.rms_px_after, 3)} px`],
    ]));
    out.push(table(["fitted", "value"], [
      ["joint offsets", res.joint_offsets_deg.map((v) => v.toFixed(3)).join(", ") + " °"],
      ["EI scale", res.stiffness_calibrated ? f(res.stiffness_scale, 4) : `${f(res.stiffness_scale, 4)} (no load: unchanged)`],
      ["fit RMS", `${f(res.fit_rms_px, 3)} px`],
      ...res.camera_rotation_deg.map((rot, k) => [`camera ${k + 1} moved`,
        `${Math.hypot(...rot).toFixed(3)}°, ${Math.hypot(...res.camera_translation_mm[k]).toFixed(2)} mm`]),
    ]));
    return out;
  }
  async function runAct(fn) {
    try { renderRun(await fn()); } catch (e) { $("mcal-msg").textContent = e.message; }
    refresh();
  }
  // The run moves the robot: its poses are shown first, and it starts only on confirmation.
  let plan = null;
  function showPlan(p) {
    plan = p;
    const list = $("mcal-plan");
    list.hidden = !p;
    $("mcal-confirm").hidden = $("mcal-back").hidden = !p;
    $("mcal-start").hidden = !!p;
    if (!p) { list.replaceChildren(); return; }
    const mass = parseFloat($("mcal-mass").value);
    const g = Number.isFinite(mass) ? mass : p.mass_g;
    const deg = (q) => q.map((v) => (v * DEG).toFixed(1)).join(", ");
    const items = p.poses.map((pose, k) => el("li", { textContent:
      `pose ${k + 1}: (${deg(pose.q_rad)})°, unloaded` + (pose.load ? `, then with ${g} g hung` : "") }));
    if (p.held_out_rad) items.push(el("li", { textContent: `held out: (${deg(p.held_out_rad)})°, the joints error measured before and after` }));
    list.replaceChildren(...items);
    $("mcal-msg").textContent = `the robot will move through these ${items.length} poses (each move checked); confirm to start`;
  }
  $("mcal-start").addEventListener("click", async () => {
    try { showPlan(await request("GET", "/api/calibration/model/plan")); } catch (e) { $("mcal-msg").textContent = e.message; }
  });
  $("mcal-back").addEventListener("click", () => { showPlan(null); $("mcal-msg").textContent = ""; });
  $("mcal-confirm").addEventListener("click", () => {
    const p = plan;
    showPlan(null);
    runAct(() => {
      const mass_g = parseFloat($("mcal-mass").value);
      const body = { poses: p.poses, held_out_rad: p.held_out_rad, hang: $("mcal-ask").checked ? "ask" : "auto" };
      if (Number.isFinite(mass_g)) body.mass_g = mass_g;
      return request("POST", "/api/calibration/model", body);
    });
  });
  $("mcal-hung").addEventListener("click", () => runAct(() => request("POST", "/api/calibration/model/mass",
    { action: "hung", mass_g: parseFloat($("mcal-mass").value) })));
  $("mcal-removed").addEventListener("click", () => runAct(() => request("POST", "/api/calibration/model/mass", { action: "removed" })));
  $("mcal-apply").addEventListener("click", () => runAct(async () => {
    const r = await request("POST", "/api/calibration/model/apply");
    return Object.assign(r, { message: "applied: the calibrated model and cameras are in use" });
  }));
  $("mcal-discard").addEventListener("click", () => runAct(() => request("DELETE", "/api/calibration/model")));

  // ------------------------------------------------------------ polling while the card is open
  // One request that is never a 404: the calibration in use, the open session, the run (each null when none).
  let timer = null;
  async function refresh() {
    try {
      const o = await request("GET", "/api/calibration/overview");
      renderInUse(o.in_use);
      if (!busy) renderSession(o.camera_session);
      const r = o.model_run;
      if (r || (run && !["applied", "cancelled"].includes(run.status))) renderRun(r);
    } catch (e) { /* the next poll tries again */ }
  }
  function schedule() {
    clearTimeout(timer);
    if (!card.open) return;
    const fast = (run && ["running", "waiting"].includes(run.status)) || busy;
    timer = setTimeout(async () => { await refresh(); schedule(); }, fast ? 500 : 2000);
  }
  card.addEventListener("toggle", () => { if (card.open) refresh().then(schedule); else clearTimeout(timer); });
  renderSession(null);
  renderRun(null);
  refresh();  // what is in use, once at load (the card polls only while open)
})();
