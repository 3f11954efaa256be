// The station's JSON API, its WebSockets and the dead-man's worker. The session cookie rides along
// (same origin); the browser adds the Origin header the station checks.

export async function call(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers["content-type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const r = await fetch(path, init);
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    const detail = data && data.detail ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail))
                                       : r.statusText;
    throw new Error(detail);
  }
  return data;
}

export const get = (path) => call("GET", path);
export const post = (path, body) => call("POST", path, body === undefined ? {} : body);
export const put = (path, body) => call("PUT", path, body);

export async function waitJob(job, timeoutS = 600) {
  return get(`/api/jobs/${job.id}?wait_s=${timeoutS}`);
}

function wsUrl(path) {
  return (location.protocol === "https:" ? "wss://" : "ws://") + location.host + path;
}

// /api/events: station messages. Reconnects when the connection drops.
export function events(onMessage, onState) {
  let ws = null;
  const open = () => {
    ws = new WebSocket(wsUrl("/api/events"));
    ws.onopen = () => onState(true);
    ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
    ws.onclose = () => { onState(false); setTimeout(open, 500); };
  };
  open();
}

// The dead-man: keep-alives from a Web Worker over /api/deadman (static/deadman.js);
// onMessage gets its {connected} and {beats} reports.
export function deadman(onMessage) {
  const worker = new Worker("/static/deadman.js");
  worker.onmessage = (ev) => onMessage(ev.data);
  return worker;
}

// /api/live: per frame a JSON message then the JPEG as a binary message; the station
// sends the next (newest) frame when the page asks for it with "next". The page asks as
// soon as a frame arrives (one frame in flight while it draws this one) and draws the
// newest it has when the previous one is drawn: a slow page draws fewer frames, never
// older ones. onFrame(meta, blob, drawn) must call drawn() once the frame is on screen.
export function live(onFrame) {
  const open = () => {
    const ws = new WebSocket(wsUrl("/api/live"));
    ws.binaryType = "blob";
    let meta = null, drawing = false, pending = null;
    const draw = (m, blob) => {
      drawing = true;
      onFrame(m, blob, () => {
        drawing = false;
        if (pending) { const [pm, pb] = pending; pending = null; draw(pm, pb); }
      });
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") { meta = JSON.parse(ev.data); return; }
      const m = meta;
      meta = null;
      if (ws.readyState === 1) ws.send("next");
      if (!m) return;
      if (drawing) pending = [m, ev.data]; else draw(m, ev.data);
    };
    ws.onclose = () => setTimeout(open, 500);
  };
  open();
}
