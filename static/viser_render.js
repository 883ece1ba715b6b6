// Cheaper rendering of the 3-D view (viser's client in the iframe /viser/), loaded before
// viser's own script by app/dashboard/viser_proxy.py. Issue 12: on a machine without a GPU
// (WebGL in software: SwiftShader, llvmpipe) the view's frames took most of a core and
// tracking from the page fell below 10 estimates/s. Two levers, each switchable for
// measurement and tests through window.__trirodRender = {msaa, preserve, capFps, tailFps, liftMs,
// renderer} set before this script runs (null or absent: automatic; renderer: the renderer's name
// to decide by instead of the one WebGL reports):
//
// 1. WebGL context attributes. When the renderer is a software one (WEBGL_debug_renderer_info),
//    the view's context is asked for without multisampling (antialias: false) and without
//    preserveDrawingBuffer (no copy of the frame into a kept buffer per frame; the dashboard
//    never reads the canvas back). With a real GPU both stay as viser asks.
// 2. A frame budget. viser draws every frame for 250 ms after each scene message, which is
//    continuously while tracking (an estimate every ~100 ms), and most of those frames draw the
//    same picture again (they are there for the update's asynchronous tails: texture uploads and
//    the like). On a software renderer, frames requested through requestAnimationFrame are
//    spaced: a frame that follows a new scene message (any message from a Worker of this page:
//    viser decodes its WebSocket there) comes at least 1/capFps s (30 per s) after the previous
//    one, any other frame at least 1/tailFps s (4 per s) after it; "the previous one" is the last
//    frame in which WebGL drew (a frame that only ran other callbacks, such as a probe's counter,
//    costs nothing and spends no budget). With a GPU nothing is spaced.
//    Any pointer, touch, wheel or key event in the view lifts the budget for liftMs (1 s), so
//    orbiting the camera stays as fluid as the machine allows. Every callback still runs, in
//    order, with its frame's timestamp: only its frame may come later.
//
// 3. viser's own "Software WebGL rendering detected" notice (its client shows it on such a
//    renderer) lay over the top-left of the view, over the robot on a tablet: it becomes a one-line
//    note in the view's bottom-left corner with a 44 px close button, and once closed it stays
//    closed in this browser (localStorage "trirod_webgl_notice_dismissed").
//
// What was decided is in window.__trirodRenderState (read by the tests and the benchmark).
(() => {
  "use strict";
  if (window.__trirodRenderState) return;
  const opts = Object.assign({ msaa: null, preserve: null, capFps: null, tailFps: null, liftMs: 1000, renderer: null }, window.__trirodRender || {});
  const SOFTWARE = /swiftshader|llvmpipe|softpipe|software|basic render/i;
  const state = window.__trirodRenderState = {
    renderer: null, software: null, contexts: [], capFps: 0, tailFps: 0, liftMs: opts.liftMs,
    frames: 0, drawn: 0, delayed: 0, messages: 0, liftedUntil: 0,
  };
  const origGetContext = HTMLCanvasElement.prototype.getContext;

  // --- what renders WebGL here (asked once, on a throw-away context)
  function detect() {
    if (state.software !== null) return state.software;
    let renderer = "";
    try {
      const gl = origGetContext.call(document.createElement("canvas"), "webgl", { antialias: false });
      if (gl) {
        const info = gl.getExtension("WEBGL_debug_renderer_info");
        renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER) || "");
        const lose = gl.getExtension("WEBGL_lose_context");
        if (lose) lose.loseContext();
      }
    } catch (e) { renderer = ""; }
    state.renderer = opts.renderer !== null ? String(opts.renderer) : renderer;
    state.software = SOFTWARE.test(state.renderer);
    state.capFps = opts.capFps !== null ? Number(opts.capFps) || 0 : (state.software ? 30 : 0);
    state.tailFps = opts.tailFps !== null ? Number(opts.tailFps) || 0 : (state.software ? 4 : 0);
    return state.software;
  }

  // --- 1. context attributes
  HTMLCanvasElement.prototype.getContext = function (type, attrs) {
    if (type !== "webgl" && type !== "webgl2") return origGetContext.call(this, type, attrs);
    const software = detect();
    const asked = Object.assign({}, attrs);
    const msaa = opts.msaa !== null ? !!opts.msaa : !software;
    const preserve = opts.preserve !== null ? !!opts.preserve : !software;
    if (!msaa) asked.antialias = false;
    if (!preserve) asked.preserveDrawingBuffer = false;
    const gl = origGetContext.call(this, type, asked);
    if (gl && !state.contexts.some((c) => c.canvas === this)) {
      const got = gl.getContextAttributes ? gl.getContextAttributes() : {};
      state.contexts.push({ canvas: this, type, antialias: !!(got && got.antialias),
                            preserveDrawingBuffer: !!(got && got.preserveDrawingBuffer) });
    }
    return gl;
  };

  // --- 2. the frame budget
  const nativeRaf = window.requestAnimationFrame.bind(window);
  const nativeCaf = window.cancelAnimationFrame.bind(window);
  let pending = new Map();  // our id -> callback, run together at the next allowed frame
  let nextId = 1, rafId = null, timer = null, last = -Infinity, drawnMessages = 0;
  const SLACK_MS = 6;       // a frame due within this of now is asked for now (vsync jitter)

  let drew = false;         // set by any WebGL draw call
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!C) continue;
    for (const name of ["drawArrays", "drawElements", "drawArraysInstanced", "drawElementsInstanced", "drawRangeElements"]) {
      const orig = C.prototype[name];
      if (typeof orig === "function") C.prototype[name] = function (...args) { drew = true; return orig.apply(this, args); };
    }
  }

  let running = false;      // in a frame's callbacks: the next frame is decided after them
  function runFrame(t) {
    rafId = null;
    const seen = state.messages;
    state.frames += 1;
    const cbs = pending;
    pending = new Map();
    drew = false;
    running = true;
    for (const cb of cbs.values()) {
      try { cb(t); } catch (e) { setTimeout(() => { throw e; }); }
    }
    running = false;
    if (drew) { last = t; drawnMessages = seen; state.drawn += 1; }
    askFrame();
  }
  function askFrame() {
    if (running || rafId !== null || timer !== null || pending.size === 0) return;
    const now = performance.now();
    const fps = state.messages !== drawnMessages ? state.capFps : state.tailFps;
    const wait = fps > 0 && now >= state.liftedUntil ? last + 1000 / fps - now - SLACK_MS : 0;
    if (wait <= 0) { rafId = nativeRaf(runFrame); return; }
    state.delayed += 1;
    timer = setTimeout(() => { timer = null; askFrame(); }, wait);
  }
  window.requestAnimationFrame = function (cb) {
    if (typeof cb !== "function") return nativeRaf(cb);  // let the browser throw its own error
    detect();
    const id = nextId++;
    pending.set(id, cb);
    askFrame();
    return id;
  };
  window.cancelAnimationFrame = function (id) {
    pending.delete(id);
    if (pending.size === 0) {
      if (rafId !== null) { nativeCaf(rafId); rafId = null; }
      if (timer !== null) { clearTimeout(timer); timer = null; }
    }
  };
  function reconsider() {  // something changed while a frame waits: it may be due sooner now
    if (timer !== null) { clearTimeout(timer); timer = null; askFrame(); }
  }
  const OrigWorker = window.Worker;
  if (OrigWorker) {
    const Counted = function (url, options) {
      const w = new OrigWorker(url, options);
      w.addEventListener("message", () => { state.messages += 1; reconsider(); });
      return w;
    };
    Counted.prototype = OrigWorker.prototype;
    window.Worker = Counted;
  }
  function lift() {  // a person is using the view: frames as fast as the machine allows, now
    state.liftedUntil = performance.now() + state.liftMs;
    reconsider();
  }
  for (const ev of ["pointerdown", "pointermove", "touchstart", "touchmove", "wheel", "keydown"]) {
    window.addEventListener(ev, lift, { capture: true, passive: true });
  }

  // --- 3. the software renderer's notice: a corner, dismissible
  const NOTICE = "#webgl-software-rendering";  // the id viser's client gives it
  const DISMISSED = "trirod_webgl_notice_dismissed";
  const style = document.createElement("style");
  style.textContent = `
    .mantine-Notifications-root:has(${NOTICE}) { top:auto !important; bottom:8px !important; left:8px !important; }
    ${NOTICE} { min-height:44px; max-width:18em; padding-top:0 !important; padding-bottom:0 !important;
                padding-inline-end:0 !important; opacity:.88; box-shadow:none !important; }
    ${NOTICE} .mantine-Notification-title { font-size:12px; margin:0; }
    ${NOTICE} .mantine-Notification-description { display:none; }
    ${NOTICE} .mantine-Notification-closeButton { width:44px !important; height:44px !important; min-width:44px;
                                                   min-height:44px; flex:none; }
    html.trirod-notice-dismissed ${NOTICE} { display:none !important; }`;
  (document.head || document.documentElement).appendChild(style);
  let dismissed = false;
  try { dismissed = window.localStorage.getItem(DISMISSED) === "1"; } catch (e) { dismissed = false; }
  if (dismissed) document.documentElement.classList.add("trirod-notice-dismissed");
  state.noticeDismissed = dismissed;
  document.addEventListener("click", (e) => {
    const close = e.target instanceof Element && e.target.closest(`${NOTICE} .mantine-Notification-closeButton`);
    if (!close) return;
    state.noticeDismissed = true;
    try { window.localStorage.setItem(DISMISSED, "1"); } catch (err) { /* private mode: closed for this page only */ }
  }, true);
})();
