// Line plots on a 2-D canvas: planned series as lines, executed as dots, a marked sample.

const COLORS = ["#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2"];

export function plot(canvas, { t, series, dots = [], dotT = null, markT = null, yLabel = "", colors = COLORS }) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 46, R = 10, T = 8, B = 22;
  ctx.clearRect(0, 0, W, H);
  if (!t || t.length < 2) {
    ctx.fillStyle = "#6b7280"; ctx.font = "13px system-ui, sans-serif";
    ctx.fillText("no trajectory yet", L, H / 2);
    return;
  }
  let lo = Infinity, hi = -Infinity;
  for (const s of series.concat(dots)) for (const v of s) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!(hi > lo)) { hi = lo + 1; }
  const pad = 0.05 * (hi - lo); lo -= pad; hi += pad;
  const t0 = t[0], t1 = Math.max(t[t.length - 1], dotT && dotT.length ? dotT[dotT.length - 1] : t0 + 1e-9);
  const x = (v) => L + (W - L - R) * (v - t0) / (t1 - t0);
  const y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo));
  ctx.strokeStyle = "#d1d5db"; ctx.lineWidth = 1; ctx.fillStyle = "#6b7280"; ctx.font = "11px system-ui, sans-serif";
  for (let k = 0; k <= 4; k++) {
    const v = lo + (hi - lo) * k / 4;
    ctx.beginPath(); ctx.moveTo(L, y(v)); ctx.lineTo(W - R, y(v)); ctx.stroke();
    ctx.fillText(v.toFixed(2), 2, y(v) + 4);
  }
  for (let k = 0; k <= 5; k++) {
    const v = t0 + (t1 - t0) * k / 5;
    ctx.fillText(v.toFixed(1) + " s", x(v) - 12, H - 6);
  }
  series.forEach((s, j) => {
    ctx.strokeStyle = colors[j % colors.length]; ctx.lineWidth = 1.5; ctx.beginPath();
    s.forEach((v, i) => (i ? ctx.lineTo(x(t[i]), y(v)) : ctx.moveTo(x(t[i]), y(v))));
    ctx.stroke();
  });
  if (dotT) dots.forEach((s, j) => {
    ctx.fillStyle = colors[j % colors.length];
    const every = Math.max(1, Math.floor(s.length / 300));
    for (let i = 0; i < s.length; i += every) ctx.fillRect(x(dotT[i]) - 1.5, y(s[i]) - 1.5, 3, 3);
  });
  if (markT !== null && markT !== undefined) {
    ctx.strokeStyle = "#dc2626"; ctx.lineWidth = 2; ctx.setLineDash([4, 3]);
    ctx.beginPath(); ctx.moveTo(x(markT), T); ctx.lineTo(x(markT), H - B); ctx.stroke(); ctx.setLineDash([]);
  }
  if (yLabel) { ctx.fillStyle = "#374151"; ctx.fillText(yLabel, L + 4, T + 10); }
}

export function columns(rows) {
  // [[a0, b0, ...], [a1, b1, ...]] -> [[a0, a1, ...], [b0, b1, ...]]
  if (!rows || !rows.length) return [];
  return rows[0].map((_, j) => rows.map((r) => r[j]));
}
