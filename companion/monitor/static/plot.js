// A small canvas line plot: each watched statistic divided by its threshold over the last
// windowS seconds (so every threshold is the red line at 1). Written here rather than
// vendored: a few lines of canvas do what the page needs, with no licence to carry.
"use strict";

const PLOT_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#17becf"];

function drawPlot(canvas, hist, windowS) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr)) { canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr); }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const left = 34, right = 6, top = 6, bottom = 18;
  const samples = hist.samples;
  const tMax = samples.length ? samples[samples.length - 1][0] : 0;
  const tMin = tMax - windowS;
  let yMax = 2;
  for (const [, values] of samples) {
    values.forEach((v, k) => {
      const thr = hist.thresholds[k];
      if (v !== null && thr) yMax = Math.max(yMax, Math.min(10, (v / thr) * 1.1));
    });
  }
  const x = (t) => left + ((t - tMin) / windowS) * (w - left - right);
  const y = (r) => top + (1 - r / yMax) * (h - top - bottom);
  // axes and grid
  g.strokeStyle = "#ddd"; g.fillStyle = "#666"; g.font = "10px sans-serif"; g.lineWidth = 1;
  for (let r = 0; r <= yMax; r += yMax > 5 ? 2 : 0.5) {
    g.beginPath(); g.moveTo(left, y(r)); g.lineTo(w - right, y(r)); g.stroke();
    g.fillText(r.toFixed(1), 2, y(r) + 3);
  }
  for (let s = 0; s <= windowS; s += 10) g.fillText("-" + (windowS - s) + "s", x(tMin + s) - 10, h - 4);
  // the threshold
  g.strokeStyle = "#d0021b"; g.lineWidth = 2; g.setLineDash([6, 4]);
  g.beginPath(); g.moveTo(left, y(1)); g.lineTo(w - right, y(1)); g.stroke(); g.setLineDash([]);
  // one line per channel
  hist.channels.forEach((name, k) => {
    const thr = hist.thresholds[k];
    if (!thr) return;
    g.strokeStyle = PLOT_COLOURS[k % PLOT_COLOURS.length]; g.lineWidth = 1.5;
    g.beginPath();
    let pen = false;
    for (const [t, values] of samples) {
      const v = values[k];
      if (v === null || t < tMin) { pen = false; continue; }
      const px = x(t), py = y(Math.min(yMax, v / thr));
      if (pen) g.lineTo(px, py); else g.moveTo(px, py);
      pen = true;
    }
    g.stroke();
  });
}
