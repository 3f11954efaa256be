// The station's JSON API and its two WebSockets. The session cookie rides along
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

// /api/events: station messages; sends a keep-alive every 50 ms (the dead-man of a replay
// on a real arm wants one at least every 200 ms). Reconnects when the connection drops.
export function events(onMessage, onState) {
  let ws = null, timer = null;
  const open = () => {
    ws = new WebSocket(wsUrl("/api/events"));
    ws.onopen = () => {
      onState(true);
      timer = setInterval(() => { if (ws.readyState === 1) ws.send('{"type":"keepalive"}'); }, 50);
    };
    ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
    ws.onclose = () => { clearInterval(timer); onState(false); setTimeout(open, 500); };
  };
  open();
}

// /api/live: per frame a JSON message then the JPEG as a binary message.
export function live(onFrame) {
  let ws = null, meta = null;
  const open = () => {
    ws = new WebSocket(wsUrl("/api/live"));
    ws.binaryType = "blob";
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") { meta = JSON.parse(ev.data); return; }
      if (meta) onFrame(meta, ev.data);
      meta = null;
    };
    ws.onclose = () => setTimeout(open, 500);
  };
  open();
}
