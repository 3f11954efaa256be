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
// sends the next (newest) frame when the page asks for it with "next", once it drew this
// one: a slow page gets fewer frames, never older ones.
export function live(onFrame) {
  let ws = null, meta = null;
  const open = () => {
    ws = new WebSocket(wsUrl("/api/live"));
    ws.binaryType = "blob";
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") { meta = JSON.parse(ev.data); return; }
      const socket = ws;
      let asked = false;
      const next = () => { if (!asked && socket.readyState === 1) { asked = true; socket.send("next"); } };
      if (meta) onFrame(meta, ev.data, next); else next();
      meta = null;
    };
    ws.onclose = () => setTimeout(open, 500);
  };
  open();
}
