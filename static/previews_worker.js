// Camera previews off the page's main thread. The 3-D view (viser) renders continuously on
// the main thread; polled from there, each preview waited behind its frames (0.3 to 0.6 s
// behind a move on a 2-core machine). Here each camera's JPEG is fetched, decoded and drawn
// onto the page's canvas (an OffscreenCanvas) by this worker, and shows at the next
// composited frame without a main-thread task.
//
// Fetched when there is something new: the page passes on the previews' sequence number from
// the state stream ({type: "seq"}, within 50 ms of a new preview), and the worker fetches each
// camera whose preview it does not have, one request per camera at a time (a newer number
// that arrives meanwhile is fetched right after). A slow poll (conditional: 304 when nothing is
// new) covers a state stream that is reconnecting. Polling every 60 ms instead cost the tablet
// about 33 requests a second for nothing while the robot rests.
const cams = new Map();  // index -> {url, canvas, ctx, seq, overlay, busy, again}
let overlay = true;
const FALLBACK_POLL_MS = 1000;

async function fetchPreview(cam) {
  if (cam.busy) { cam.again = true; return; }
  cam.busy = true;
  try {
    const headers = cam.seq !== null && cam.overlay === overlay ? { "If-None-Match": `"${cam.seq}"` } : {};
    const asked = overlay;
    const r = await fetch(`${cam.url}?overlay=${asked}`, { cache: "no-store", headers, credentials: "same-origin" });
    if (r.ok) {  // 304: nothing new
      const seq = r.headers.get("X-Frame-Seq");
      const taken = parseFloat(r.headers.get("X-Frame-Time"));
      const bitmap = await createImageBitmap(await r.blob());
      if (cam.canvas.width !== bitmap.width || cam.canvas.height !== bitmap.height) {
        cam.canvas.width = bitmap.width; cam.canvas.height = bitmap.height;
      }
      cam.ctx.drawImage(bitmap, 0, 0);
      bitmap.close();
      cam.seq = seq; cam.overlay = asked;
      postMessage({ index: cam.index, seq, taken, age: Date.now() / 1000 - taken, width: cam.canvas.width });
    } else if (r.status !== 304) {
      postMessage({ index: cam.index, error: `HTTP ${r.status}` });
    }
  } catch (e) {
    postMessage({ index: cam.index, error: String(e) });
  }
  cam.busy = false;
  if (cam.again) { cam.again = false; fetchPreview(cam); }  // something newer was announced meanwhile
}

function poll() {
  for (const cam of cams.values()) fetchPreview(cam);
  setTimeout(poll, FALLBACK_POLL_MS);
}

onmessage = (ev) => {
  const m = ev.data;
  if (m.type === "camera") {
    const cam = { index: m.index, url: m.url, canvas: m.canvas, ctx: m.canvas.getContext("2d"), seq: null,
                  overlay: null, busy: false, again: false };
    cams.set(m.index, cam);
    fetchPreview(cam);
    if (cams.size === 1) setTimeout(poll, FALLBACK_POLL_MS);
  } else if (m.type === "seq") {
    for (const cam of cams.values()) if (String(cam.seq) !== String(m.seq)) fetchPreview(cam);
  } else if (m.type === "overlay") {
    overlay = !!m.overlay;
    for (const cam of cams.values()) fetchPreview(cam);
  }
};
