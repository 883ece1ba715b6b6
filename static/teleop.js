// TriRod dashboard: the "Teleoperation" card. Who holds control of the robot (a haptic master
// through WS /api/teleop, or this page), what its control does, its mapping, its link and the
// passivity observer's energy; "Take control" and "Release" are explicit. Self-contained: it
// builds its card, reads the state the page already receives (the "trirod-state" event of
// app.js) and opens its own WS /api/teleop only while this page takes or holds control.
"use strict";
(() => {
  const panel = document.getElementById("panel");
  if (!panel) return;
  const el = (tag, props, ...kids) => {
    const e = document.createElement(tag);
    Object.assign(e, props || {});
    for (const k of kids) e.append(k);
    return e;
  };
  const set = (e, v) => { if (e.textContent !== v) e.textContent = v; };
  const ms = (p) => (p && p.p95 !== null ? `${p.p50.toFixed(1)} / ${p.p95.toFixed(1)} ms` : "-");
  const mj = (v) => (v === null || v === undefined ? "-" : (v * 1000).toFixed(2));

  // ---------------------------------------------------------------- the card
  const summary = el("span", { className: "muted", id: "tele-summary", textContent: "nobody holds control" });
  const take = el("button", { id: "tele-take", textContent: "Take control",
                              title: "hold control from this page: no master can move the robot meanwhile" });
  const release = el("button", { id: "tele-release", className: "secondary", textContent: "Release", disabled: true });
  const rows = {};
  const row = (key, label) => { rows[key] = el("td", { textContent: "-" }); return el("tr", {}, el("th", { textContent: label }), rows[key]); };
  const table = el("table", {}, row("holder", "holder"), row("state", "control"), row("mapping", "mapping"),
                   row("link", "round trip"), row("rate", "samples"), row("energy", "energy"));
  const plot = el("canvas", { id: "tele-energy", width: 360, height: 70,
                              ariaLabel: "passivity observer's energy over the last 30 s, with the threshold" });
  const msg = el("p", { id: "tele-msg", className: "msg", role: "status" });
  const card = el("details", { className: "card", id: "card-teleop" },
    el("summary", {}, el("h2", { textContent: "Teleoperation" }), summary),
    el("div", { className: "buttons" }, take, release), table,
    el("p", { className: "muted", textContent: "energy the operator put into the force channel (mJ): below zero the " +
              "channel produced energy; the dashed line is the threshold" }), plot, msg);
  panel.appendChild(card);

  let ws = null, holding = false, busy = false, pendingRelease = false;  // this page's own session

  // ---------------------------------------------------------------- the state
  const energy = [];  // [time, energy J]
  let threshold = 0.001, lastPart = null;
  document.addEventListener("trirod-state", (ev) => render(ev.detail));

  function render(s) {
    const t = s.teleop;
    if (!t) return;
    const h = t.holder;
    const mine = ws !== null && holding;
    const who = h ? `${h.name} (${h.role === "dashboard" ? "this or another page" : "master"}, ${h.address})` : "nobody";
    set(summary, h ? `${mine ? "this page" : h.name} holds control` + (h.role === "master" ? `: ${t.state}` : "")
                   : "nobody holds control");
    summary.className = h && h.role === "master" && t.state === "engaged" ? "pill ok" : "muted";
    set(rows.holder, h ? `${who} since ${new Date(h.since * 1000).toLocaleTimeString()}` : "nobody (the page's controls move the robot)");
    set(rows.state, h ? (h.role === "master" ? t.state + (t.reason ? `: ${t.reason}` : "") : "held by a page: no master can move the robot")
                      : `${t.sessions} session(s) watching`);
    const m = t.mapping;
    set(rows.mapping, m ? `x ${m.scale} position, x ${m.force_scale} force (at most ${m.force_limit_n} N), ` +
                          `guard ${m.passivity ? "on" : "off"}` : "-");
    const st = t.stats || t.last_session;
    set(rows.link, st && st.rtt_ms.p95 !== null ? `${ms(st.rtt_ms)} p50 / p95` + (t.stats ? "" : " (last session)")
                                                 : "- (the master reports its round trips in its samples)");
    set(rows.rate, st ? `${st.samples_received} received, ${st.samples_lost} lost, interval ${ms(st.sample_interval_ms)}, ` +
                        `jitter ${st.sample_jitter_ms === null ? "-" : st.sample_jitter_ms.toFixed(2) + " ms"}` : "-");
    const p = t.passivity;
    set(rows.energy, p ? `${mj(p.energy_j)} mJ (lowest ${mj(p.minimum_j)}, produced lately ${mj(p.generated_j)}), ` +
                         `guard ${(100 * p.guard).toFixed(0)} %` + (p.active ? " ACTIVE" : "") + (p.reported ? "" : ", estimated")
                       : "-");
    rows.energy.className = p && p.active ? "bad" : "";
    take.disabled = mine || busy;
    release.disabled = !mine || busy;
    if (p && t !== lastPart) {
      threshold = p.threshold_j;
      energy.push([s.time, p.energy_j]);
      while (energy.length && energy[0][0] < s.time - 30) energy.shift();
      draw();
    }
    lastPart = t;
  }

  function draw() {
    const c = plot.getContext("2d"), w = plot.width, hgt = plot.height;
    c.clearRect(0, 0, w, hgt);
    if (energy.length < 2) return;
    const t1 = energy[energy.length - 1][0], t0 = t1 - 30;
    let lo = -2 * threshold, hi = 2 * threshold;
    for (const [, e] of energy) { lo = Math.min(lo, e); hi = Math.max(hi, e); }
    const x = (t) => ((t - t0) / 30) * w, y = (e) => hgt - 4 - ((e - lo) / (hi - lo)) * (hgt - 8);
    c.strokeStyle = "#3a404c"; c.beginPath(); c.moveTo(0, y(0)); c.lineTo(w, y(0)); c.stroke();
    c.setLineDash([4, 4]); c.strokeStyle = "#e5484d"; c.beginPath(); c.moveTo(0, y(-threshold)); c.lineTo(w, y(-threshold)); c.stroke();
    c.setLineDash([]); c.strokeStyle = "#3d8bfd"; c.beginPath();
    energy.forEach(([t, e], i) => (i ? c.lineTo(x(t), y(e)) : c.moveTo(x(t), y(e))));
    c.stroke();
  }

  // ---------------------------------------------------------------- take and release
  const say = (text) => set(msg, text);

  function open() {
    return new Promise((resolve, reject) => {
      const s = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/teleop`);
      s.onopen = () => { s.send(JSON.stringify({ type: "hello", name: "dashboard page", role: "dashboard" })); resolve(s); };
      s.onerror = () => reject(new Error("the teleoperation channel did not open (token?)"));
      s.onclose = () => { if (ws === s) { ws = null; holding = false; busy = false; take.disabled = false; release.disabled = true; } };
      s.onmessage = (ev) => onMessage(JSON.parse(ev.data));
    });
  }

  function onMessage(m) {
    if (m.type === "status") {
      holding = m.you_hold_control;
      busy = false;
      if (m.reason) say(m.reason);
      if (!holding && ws && pendingRelease) { ws.close(); ws = null; pendingRelease = false; }
    } else if (m.type === "error") {
      busy = false;
      if (m.detail.startsWith("control is held by") && confirm(`${m.detail}.\n\nTake control over from it?`)) {
        busy = true;
        ws.send(JSON.stringify({ type: "take", take_over: true }));
      } else {
        say(m.detail);
        if (!holding && ws) { ws.close(); ws = null; }
      }
    }
    take.disabled = holding || busy;
    release.disabled = !holding || busy;
  }

  take.addEventListener("click", async () => {
    busy = true; take.disabled = true;
    try {
      if (!ws) ws = await open();
      ws.send(JSON.stringify({ type: "take" }));
    } catch (e) { busy = false; take.disabled = false; say(e.message); }
  });
  release.addEventListener("click", () => {
    if (!ws) return;
    busy = true; pendingRelease = true; release.disabled = true;
    ws.send(JSON.stringify({ type: "release" }));
  });
})();
