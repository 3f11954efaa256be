// The station page: one state machine over the API (idle -> teaching -> taught -> planned
// -> rehearsed -> replaying -> done / stopped), the live view, the 3-D view and the plots.
import { deadman, events, get, live, post, put, waitJob } from "/static/api.js";
import { columns, plot } from "/static/plots.js";
import { View3D } from "/static/view3d.js";

const $ = (id) => document.getElementById(id);
const COLOR = { taught: 0xf59e0b, planned: 0x2563eb, executed: 0x16a34a };

const page = {
  phase: "idle", demonstrationId: null, trajectoryId: null, dryRunId: null, runId: null, trajectory: null,
  worstT: null, run: null, marks: 0,
  stats: { frames: 0, shown: [], latencyMs: [], lastMeta: null },
  deadman: { connected: false, beats: 0 },
};
window.station = page;               // read by the browser tests and handy in the console

const view = new View3D($("view3d"));

function say(text, isError = false) {
  $("message").textContent = text;
  $("message").style.color = isError ? "#fca5a5" : "#fde68a";
}

function setPhase(phase) {
  page.phase = phase;
  const badge = $("state");
  badge.textContent = phase;
  badge.dataset.state = phase;
  const teaching = phase === "teaching", busy = ["teaching", "planning", "rehearsing", "replaying"].includes(phase);
  view.maxFps = teaching ? 3 : 10;         // while teaching, the CPU goes to the live view (the path grows 3x a second)
  $("teach-start").disabled = busy;
  $("teach-mark").disabled = !teaching;
  $("teach-process").disabled = !teaching;
  $("teach-stop").disabled = !teaching;
  $("plan").disabled = busy || page.demonstrationId === null;
  $("dryrun").disabled = busy || page.trajectoryId === null;
  $("animate").disabled = page.trajectoryId === null;
  $("replay").disabled = busy || page.trajectoryId === null || !["rehearsed", "done", "stopped"].includes(phase);
  const active = { idle: "step-teach", teaching: "step-teach", taught: "step-plan", planning: "step-plan",
                   planned: "step-dryrun", rehearsing: "step-dryrun", rehearsed: "step-replay",
                   replaying: "step-replay", done: "step-replay", stopped: "step-replay" }[phase];
  document.querySelectorAll(".step").forEach((el) => el.classList.toggle("active", el.id === active));
}

async function guarded(fn) {
  try { await fn(); } catch (e) { say(e.message, true); setPhase(page.failedBack || "idle"); }
}

// ------------------------------------------------------------------ teach
$("teach-start").onclick = () => guarded(async () => {
  const max = parseFloat($("teach-max").value);
  const body = { mode: $("teach-mode").value, program: $("program").value || null,
                 max_duration_s: Number.isFinite(max) ? max : null };
  view.setPath("taught", [], COLOR.taught);
  view.setPath("planned", [], COLOR.planned);
  view.setPath("executed", [], COLOR.executed);
  view.setWorst(null);
  $("teach-process").dataset.on = "false";
  $("teach-process").textContent = "Process on";
  const job = await post("/api/teach/start", body);
  page.failedBack = "idle";
  setPhase("teaching");
  say("teaching: move the tool; Mark marks a waypoint or an event");
  const done = await waitJob(job);
  if (done.state === "failed") throw new Error(done.error);
  const r = done.result;
  page.demonstrationId = r.demonstration_id;
  $("teach-result").textContent = `${r.samples} samples, ${r.events} events, ${r.duration_s.toFixed(1)} s ` +
                                  `(stopped by ${r.stopped_by}); ${r.file}`;
  setPhase("taught");
  say(`recorded ${r.samples} samples: plan it next`);
});
$("teach-mark").onclick = () => guarded(async () => {
  await post("/api/teach/mark");
  page.marks += 1;
  say(`mark ${page.marks} recorded`);
});
$("teach-process").onclick = () => guarded(async () => {
  const b = $("teach-process"), on = b.dataset.on !== "true";
  const r = await post("/api/teach/process", { on });
  b.dataset.on = String(on);
  b.textContent = on ? "Process off" : "Process on";
  say(`recorded ${r.event}`);
});
$("teach-stop").onclick = () => guarded(() => post("/api/teach/stop"));

// ------------------------------------------------------------------ plan
$("plan").onclick = () => guarded(async () => {
  page.failedBack = "taught";
  setPhase("planning");
  const options = { speed: parseFloat($("plan-speed").value), mode: $("plan-mode").value };
  const done = await waitJob(await post("/api/plan", { demonstration_id: page.demonstrationId, options }));
  if (done.state === "failed") throw new Error(done.error);
  page.trajectoryId = done.result.trajectory_id;
  page.dryRunId = null;
  $("plan-result").textContent = done.result.summary;
  await showTrajectory();
  setPhase("planned");
  say(`planned ${done.result.duration_s.toFixed(2)} s: rehearse it next`);
});

async function showTrajectory() {
  const tv = await get(`/api/trajectories/${page.trajectoryId}`);
  page.trajectory = tv;
  view.setPath("taught", tv.taught_m, COLOR.taught);
  view.setPath("planned", tv.planned_m, COLOR.planned);
  view.setPath("executed", [], COLOR.executed);
  view.focus(tv.planned_m);
  page.run = null;
  drawPlots();
}

function drawPlots() {
  const tv = page.trajectory;
  if (!tv) { plot($("plot-q"), {}); plot($("plot-v"), {}); return; }
  const run = page.run;
  plot($("plot-q"), { t: tv.t_s, series: columns(tv.q_rad), dots: run ? columns(run.q_rad) : [],
                      dotT: run ? run.t_s : null, markT: page.worstT });
  const ratio = columns(tv.qd_rad_s).map((s, j) => s.map((v) => Math.abs(v) / tv.qd_max_rad_s[j]));
  plot($("plot-v"), { t: tv.t_s, series: ratio.concat([tv.tcp_speed_m_s]), markT: page.worstT,
                      colors: ["#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2", "#111827"] });
}

// ------------------------------------------------------------------ dry run
$("dryrun").onclick = () => guarded(async () => {
  page.failedBack = "planned";
  setPhase("rehearsing");
  const done = await waitJob(await post("/api/dry-run", { trajectory_id: page.trajectoryId }));
  if (done.state === "failed") throw new Error(done.error);
  page.dryRunId = done.result.dry_run_id;
  await showDryRun();
  setPhase(done.result.passed ? "rehearsed" : "planned");
  say(done.result.passed ? "the dry run passed: replay it" : "the dry run FAILED: the arm will not be moved", !done.result.passed);
});

async function showDryRun() {
  const d = await get(`/api/dry-runs/${page.dryRunId}`);
  const v = $("verdict");
  v.textContent = d.passed ? "PASSED" : "FAILED";
  v.className = "verdict " + (d.passed ? "pass" : "fail");
  $("dryrun-result").textContent = d.summary + (d.worst ? `\nworst sample ${d.worst.sample}: ${d.worst.what}` : "");
  page.worstT = null;
  if (d.worst && page.trajectory) {
    const tv = page.trajectory, tw = d.worst.sample * tv.period_s;
    let k = 0;
    for (let i = 0; i < tv.t_s.length; i++) if (Math.abs(tv.t_s[i] - tw) < Math.abs(tv.t_s[k] - tw)) k = i;
    page.worstT = tw;
    view.setWorst(tv.tcp_m[k]);
  }
  drawPlots();
}

$("animate").onclick = () => guarded(async () => {
  const a = await get(`/api/trajectories/${page.trajectoryId}/animation`);
  const t0 = performance.now();
  const step = () => {
    const t = (performance.now() - t0) / 1000;
    let k = 0;
    while (k < a.t_s.length - 1 && a.t_s[k + 1] <= t) k++;
    view.setArm(a.links_m[k]);
    if (k < a.t_s.length - 1) requestAnimationFrame(step);
  };
  step();
});

// ------------------------------------------------------------------ replay
$("replay").onclick = () => guarded(async () => {
  const robot = $("robot").value.trim(), speed = parseFloat($("replay-speed").value);
  const body = { trajectory_id: page.trajectoryId, robot, speed };
  if (robot !== "sim") {
    const c = await get(`/api/replay/confirmation?trajectory_id=${page.trajectoryId}&robot=${encodeURIComponent(robot)}` +
                        `&speed=${speed}`);
    if (!(await confirmDialog(c))) { say("not confirmed: the arm was not moved"); return; }
    body.confirm = { robot: c.robot, trajectory_hash: c.trajectory_hash, approach: true };
  }
  page.failedBack = "rehearsed";
  $("override").value = 1; $("override-value").textContent = "100 %";
  view.setPath("executed", [], COLOR.executed);
  const job = await post("/api/replay", body);
  setPhase("replaying");
  say(`replaying on ${robot}: STOP stops the arm`);
  const done = await waitJob(job);
  if (done.state === "failed") throw new Error(done.error);
  const r = done.result;
  page.runId = r.run_id;
  $("replay-result").textContent = r.summary + (r.stop_latency_ms !== null ?
      `\nstop reached the arm ${r.stop_latency_ms.toFixed(2)} ms after the request, after ${r.stop_periods} ` +
      `control period(s) (period ${r.period_ms} ms)` : "");
  page.run = await get(`/api/runs/${r.run_id}`);
  view.setPath("executed", page.run.executed_m, COLOR.executed);
  drawPlots();
  setPhase(r.state === "completed" ? "done" : "stopped");
  say(r.state === "completed" ? "replay completed" : `replay stopped: ${r.cause}`, r.state !== "completed");
});

function confirmDialog(c) {
  return new Promise((resolve) => {
    const d = $("confirm");
    $("confirm-text").textContent =
      `Robot ${c.robot} will move along trajectory ${c.trajectory_hash.slice(0, 12)} ` +
      `(${c.duration_s.toFixed(1)} s at speed ${c.speed}). Approach: ${c.approach.text}, to joints ` +
      `[${c.approach.to_q_rad.map((x) => x.toFixed(3)).join(", ")}] rad.`;
    $("confirm-check").checked = false;
    $("confirm-yes").disabled = true;
    $("confirm-check").onchange = () => { $("confirm-yes").disabled = !$("confirm-check").checked; };
    $("confirm-yes").onclick = () => { d.close(); resolve(true); };
    $("confirm-no").onclick = () => { d.close(); resolve(false); };
    d.showModal();
  });
}

$("override").oninput = () => {
  const v = parseFloat($("override").value);
  $("override-value").textContent = `${Math.round(v * 100)} %`;
  put("/api/override", { value: v }).catch((e) => say(e.message, true));
};

$("stop").onclick = () => { post("/api/stop").then(() => say("STOP sent")).catch((e) => say(e.message, true)); };

// ------------------------------------------------------------------ live streams
events((m) => {
  if (m.type === "teach") {
    if (m.path_add && m.path_add.length) view.addPoints("taught", m.path_add, COLOR.taught);
  } else if (m.type === "replay" && m.phase === "streaming") {
    const frac = m.samples ? (m.sample + 1) / m.samples : 0;
    $("progress-bar").style.width = `${(100 * frac).toFixed(1)}%`;
    $("progress-text").textContent = `sample ${m.sample + 1} / ${m.samples}, t ${m.t_s.toFixed(2)} / ` +
                                     `${m.duration_s.toFixed(2)} s` +
                                     (m.deviation_mm !== undefined ? `, deviation ${m.deviation_mm.toFixed(2)} mm` : "");
    if (m.links_m) view.setArm(m.links_m);
    if (m.tcp_m) view.addPoints("executed", [m.tcp_m], COLOR.executed);
  } else if (m.type === "message") {
    say(m.text, /LOST|fault/.test(m.text));
  }
}, (connected) => { if (!connected) say("connection to the station lost; reconnecting ...", true); });

// the dead-man's keep-alives come from a worker of their own (a busy page misses none)
deadman((m) => {
  if (m.connected !== undefined) page.deadman.connected = m.connected;
  if (m.beats !== undefined) page.deadman.beats = m.beats;
});

let lastUrl = null;
live((meta, blob, drawn) => {
  // the newest pair from the cameras, drawn with the tracker's newest result (overlay_frame)
  const tracked = meta.overlay_frame !== undefined;
  const img = $("live");
  const url = URL.createObjectURL(blob);
  img.onerror = drawn;
  img.onload = () => {
    drawn();                       // the newest frame that came meanwhile is drawn next
    const now = Date.now() / 1000, st = page.stats;
    st.frames += 1;
    st.shown.push(now);
    st.latencyMs.push(1000 * (now - meta.read_unix_s));
    while (st.shown.length && now - st.shown[0] > 2.0) st.shown.shift();
    if (st.latencyMs.length > 500) st.latencyMs.shift();
    st.lastMeta = meta;
    const fps = st.shown.length > 1 ? (st.shown.length - 1) / (st.shown[st.shown.length - 1] - st.shown[0]) : 0;
    const lat = st.latencyMs[st.latencyMs.length - 1];
    $("live-stats").textContent = `${fps.toFixed(1)} fps in the page, ${lat.toFixed(0)} ms from frame to page, ` +
                                  (tracked ? `tracker ${meta.fps.toFixed(1)} fps` +
                                             (meta.skipped_pairs ? ` (newest pair; ${meta.skipped_pairs} skipped)` : "")
                                           : "waiting for the tracker");
    if (lastUrl) URL.revokeObjectURL(lastUrl);
    lastUrl = url;
  };
  img.src = url;
  if (!tracked) return;
  $("tip").textContent = meta.tip_base_mm ? meta.tip_base_mm.map((x) => x.toFixed(1)).join(", ") : "-";
  $("markers").textContent = meta.valid ? String(meta.markers) : "LOST";
  $("residual").textContent = meta.valid ? meta.residual_mm.toFixed(2) : "-";
  $("samples").textContent = String(meta.samples);
  const light = $("reach");
  light.dataset.state = meta.reach;
  light.textContent = { ok: "reachable", edge: "edge of reach", out: "OUT OF REACH", unknown: "not tracked" }[meta.reach];
  $("reach-reason").textContent = meta.reach_reason || "";
});

// ------------------------------------------------------------------ start
(async () => {
  setPhase("idle");
  drawPlots();
  try {
    view.setCell(await get("/api/cell"));
    const s = await get("/api/status");
    const last = s.last;
    if (last.demonstration && last.demonstration.state !== "recording") page.demonstrationId = last.demonstration.id;
    if (last.trajectory) { page.trajectoryId = last.trajectory.id; await showTrajectory(); }
    let phase = page.trajectoryId ? "planned" : (page.demonstrationId ? "taught" : "idle");
    if (last.dry_run && page.trajectoryId && last.dry_run.trajectory_id === page.trajectoryId) {
      page.dryRunId = last.dry_run.id;
      await showDryRun();
      if (last.dry_run.passed) phase = "rehearsed";
    }
    if (s.state !== "idle") phase = { teach: "teaching", plan: "planning", dry_run: "rehearsing", replay: "replaying" }[s.state];
    setPhase(phase);
    say("ready");
  } catch (e) { say(e.message, true); }
})();
