// The page's dead-man, in a dedicated Web Worker: its own WebSocket and its own timer, so
// a page busy drawing (or a throttled background tab) does not miss a beat. A keep-alive
// every 50 ms; the station stops a replay on a real arm when none came for 200 ms or when
// this connection closes (the page was closed or its machine lost the network).
const url = (self.location.protocol === "https:" ? "wss://" : "ws://") + self.location.host + "/api/deadman";
let ws = null;
let beats = 0;

function open() {
  ws = new WebSocket(url);
  ws.onopen = () => self.postMessage({ connected: true });
  ws.onclose = () => { self.postMessage({ connected: false }); setTimeout(open, 500); };
}

setInterval(() => {
  if (ws !== null && ws.readyState === 1) {
    ws.send('{"type":"keepalive"}');
    beats += 1;
    if (beats % 20 === 0) self.postMessage({ beats });
  }
}, 50);
open();
