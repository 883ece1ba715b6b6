// Injected into the viser page (the dashboard's 3-D view) by the browser tests and
// `trirod bench dashboard`. viser decodes its WebSocket messages in a Web Worker and posts
// them to the page; this wraps window.Worker to record, on the browser's clock, when scene
// updates of given nodes reach the page and the animation frame after each (when three.js
// draws them), and counts animation frames and, of them, those in which WebGL drew (``drawn``:
// the 3-D view's frames; a frame with nothing to draw is nearly free).
(() => {
  if (!location.pathname.startsWith("/viser")) return;
  const nodes = { "/robot/rods": "rods", "/estimate/force": "force" };
  const probe = { rods: [], force: [], frames: 0, drawn: 0, batches: 0 };
  let drew = false;
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!C) continue;
    for (const name of ["drawArrays", "drawElements", "drawArraysInstanced", "drawElementsInstanced", "drawRangeElements"]) {
      const orig = C.prototype[name];
      if (typeof orig !== "function") continue;
      C.prototype[name] = function (...args) { drew = true; return orig.apply(this, args); };
    }
  }
  window.__trirodProbe = probe;
  const now = () => performance.timeOrigin + performance.now();
  const OrigWorker = window.Worker;
  function ProbedWorker(url, options) {
    const w = new OrigWorker(url, options);
    w.addEventListener("message", (ev) => {
      const d = ev.data;
      if (!d || !Array.isArray(d.messages)) return;
      const t = now();
      probe.batches += 1;
      const seen = new Set();
      for (const m of d.messages) {
        const key = m && nodes[m.name];
        if (key && !seen.has(key)) {
          seen.add(key);
          const rec = { t_msg: t, t_frame: null };
          probe[key].push(rec);
          requestAnimationFrame(() => { rec.t_frame = now(); });
        }
      }
    });
    return w;
  }
  ProbedWorker.prototype = OrigWorker.prototype;
  window.Worker = ProbedWorker;
  const tick = () => {
    probe.frames += 1;
    if (drew) { probe.drawn += 1; drew = false; }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
})();
