// Small canvas plots: one or more stacked panels sharing the x axis, each with line
// and/or marker series and optional error bars. No dependencies.

/** Okabe–Ito colours for accelerometers 1, 2, 3 (and extra series). */
export const COLORS = ["#D55E00", "#009E73", "#0072B2", "#CC79A7", "#E69F00", "#56B4E9", "#000000"];

function niceStep(range, count) {
  if (!(range > 0)) return 1;
  const raw = range / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const f = raw / mag;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
}

function ticks(lo, hi, count) {
  const step = niceStep(hi - lo, count);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return { values: out, step };
}

function tickLabel(v, step) {
  const d = Math.max(0, Math.min(6, -Math.floor(Math.log10(step) + 1e-9)));
  const a = Math.abs(v);
  if (a !== 0 && a < 1e-4) return v.toExponential(1).replace("-", "−");
  if (a >= 1e4 && step >= 1) return Math.round(v).toLocaleString("en-US").replace(/^-/, "−");
  return v.toFixed(d).replace(/^-/, "−");
}

function extent(values, { pad = 0.06, include } = {}) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const v of values) {
    if (Number.isFinite(v)) {
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  if (include !== undefined) {
    lo = Math.min(lo, include);
    hi = Math.max(hi, include);
  }
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-12 * Math.max(1, Math.abs(hi))) {
    const d = Math.abs(hi) > 0 ? Math.abs(hi) * 1e-3 : 1;
    return [lo - d, hi + d];
  }
  const p = (hi - lo) * pad;
  return [lo - p, hi + p];
}

/**
 * Draws `spec` on `canvas`:
 * { title?, xLabel, xRange?: [lo, hi], xTicks?: number[],
 *   panels: [{ yLabel, yRange?, series: [{ label, color, points: [{x, y, err?}],
 *              line?: true, marker?: false, dash?: [] }] }],
 *   empty?: "text when there is no data" }
 * The canvas is resized to its CSS width (height from its `height` attribute ratio).
 */
export function draw(canvas, spec) {
  canvas._plotSpec = spec;
  const dpr = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || Number(canvas.getAttribute("width")) || 600;
  const ratio = (Number(canvas.getAttribute("height")) || 300) / (Number(canvas.getAttribute("width")) || 600);
  const cssH = Math.max(160, Math.round(cssW * ratio));
  canvas.style.height = `${cssH}px`;
  if (canvas.width !== Math.round(cssW * dpr) || canvas.height !== Math.round(cssH * dpr)) {
    canvas.width = Math.round(cssW * dpr);
    canvas.height = Math.round(cssH * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, cssW, cssH);
  const font = getComputedStyle(canvas).fontFamily || "sans-serif";
  const ink = "#1d2733";
  const grid = "#dde3ea";
  ctx.font = `12px ${font}`;

  const panels = spec.panels || [];
  const allX = panels.flatMap((p) => p.series.flatMap((s) => s.points.map((q) => q.x)));
  const hasData = allX.some(Number.isFinite);
  const left = 76;
  const right = 12;
  const top = spec.title ? 26 : 10;
  const legendH = panels.some((p) => p.series.some((s) => s.label)) ? 20 : 0;
  const bottom = 40 + legendH;
  const gap = 14;
  const plotW = cssW - left - right;
  const totalH = cssH - top - bottom;
  const n = Math.max(1, panels.length);
  const panelH = (totalH - gap * (n - 1)) / n;

  if (spec.title) {
    ctx.fillStyle = ink;
    ctx.font = `600 13px ${font}`;
    ctx.fillText(spec.title, left, 16);
    ctx.font = `12px ${font}`;
  }
  if (!hasData) {
    ctx.fillStyle = "#5b6775";
    ctx.textAlign = "center";
    ctx.fillText(spec.empty || "No data yet", left + plotW / 2, top + totalH / 2);
    ctx.textAlign = "left";
    return;
  }
  const [x0, x1] = spec.xRange || extent(allX, { pad: 0.02 });
  const sx = (x) => left + ((x - x0) / (x1 - x0)) * plotW;
  const xt = spec.xTicks ? { values: spec.xTicks, step: 1 } : ticks(x0, x1, Math.max(3, Math.floor(plotW / 90)));

  panels.forEach((panel, i) => {
    const ptop = top + i * (panelH + gap);
    const ys = panel.series.flatMap((s) =>
      s.points.flatMap((q) => (Number.isFinite(q.err) ? [q.y - q.err, q.y + q.err] : [q.y])),
    );
    const [y0, y1] = panel.yRange || extent(ys);
    const sy = (y) => ptop + panelH - ((y - y0) / (y1 - y0)) * panelH;
    const yt = ticks(y0, y1, Math.max(3, Math.floor(panelH / 36)));

    // Grid and y labels.
    ctx.strokeStyle = grid;
    ctx.lineWidth = 1;
    ctx.fillStyle = ink;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const v of yt.values) {
      const y = Math.round(sy(v)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(left + plotW, y);
      ctx.stroke();
      ctx.fillText(tickLabel(v, yt.step), left - 6, y);
    }
    for (const v of xt.values) {
      const x = Math.round(sx(v)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(x, ptop);
      ctx.lineTo(x, ptop + panelH);
      ctx.stroke();
    }
    ctx.strokeStyle = "#8a96a3";
    ctx.strokeRect(left + 0.5, ptop + 0.5, plotW, panelH);
    if (panel.yLabel) {
      ctx.save();
      ctx.translate(12, ptop + panelH / 2);
      ctx.rotate(-Math.PI / 2);
      ctx.textAlign = "center";
      ctx.fillText(panel.yLabel, 0, 0);
      ctx.restore();
    }

    // Series, clipped to the panel.
    ctx.save();
    ctx.beginPath();
    ctx.rect(left, ptop, plotW, panelH);
    ctx.clip();
    for (const s of panel.series) {
      const color = s.color || ink;
      ctx.strokeStyle = color;
      ctx.fillStyle = color;
      ctx.lineWidth = s.width || 1.6;
      ctx.setLineDash(s.dash || []);
      if (s.line !== false) {
        ctx.beginPath();
        let pen = false;
        for (const q of s.points) {
          if (!Number.isFinite(q.x) || !Number.isFinite(q.y)) {
            pen = false;
            continue;
          }
          if (pen) ctx.lineTo(sx(q.x), sy(q.y));
          else ctx.moveTo(sx(q.x), sy(q.y));
          pen = true;
        }
        ctx.stroke();
      }
      ctx.setLineDash([]);
      if (s.marker) {
        for (const q of s.points) {
          if (!Number.isFinite(q.x) || !Number.isFinite(q.y)) continue;
          const x = sx(q.x);
          const y = sy(q.y);
          if (Number.isFinite(q.err)) {
            ctx.lineWidth = 1;
            ctx.beginPath();
            ctx.moveTo(x, sy(q.y - q.err));
            ctx.lineTo(x, sy(q.y + q.err));
            ctx.moveTo(x - 3, sy(q.y - q.err));
            ctx.lineTo(x + 3, sy(q.y - q.err));
            ctx.moveTo(x - 3, sy(q.y + q.err));
            ctx.lineTo(x + 3, sy(q.y + q.err));
            ctx.stroke();
          }
          ctx.beginPath();
          ctx.arc(x, y, 3.2, 0, 2 * Math.PI);
          ctx.fill();
        }
      }
    }
    ctx.restore();
  });

  // x ticks and label under the last panel.
  const base = top + totalH;
  ctx.fillStyle = ink;
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (const v of xt.values) ctx.fillText(tickLabel(v, xt.step), sx(v), base + 5);
  if (spec.xLabel) ctx.fillText(spec.xLabel, left + plotW / 2, base + 21);

  // Legend: unique labels.
  const seen = new Map();
  for (const p of panels) for (const s of p.series) if (s.label && !seen.has(s.label)) seen.set(s.label, s);
  let lx = left;
  const ly = cssH - legendH / 2 - 2;
  ctx.textAlign = "left";
  ctx.textBaseline = "middle";
  for (const [label, s] of seen) {
    ctx.strokeStyle = s.color || ink;
    ctx.fillStyle = s.color || ink;
    ctx.lineWidth = 2;
    ctx.setLineDash(s.dash || []);
    if (s.line !== false) {
      ctx.beginPath();
      ctx.moveTo(lx, ly);
      ctx.lineTo(lx + 18, ly);
      ctx.stroke();
    }
    ctx.setLineDash([]);
    if (s.marker) {
      ctx.beginPath();
      ctx.arc(lx + 9, ly, 3.2, 0, 2 * Math.PI);
      ctx.fill();
    }
    ctx.fillStyle = ink;
    ctx.fillText(label, lx + 24, ly);
    lx += 24 + ctx.measureText(label).width + 18;
  }
  ctx.textBaseline = "alphabetic";
}

/** Redraws every plotted canvas on resize (their CSS width changes). */
let resizeTimer = 0;
window.addEventListener("resize", () => {
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(() => {
    for (const c of document.querySelectorAll("canvas")) if (c._plotSpec && c.isConnected) draw(c, c._plotSpec);
  }, 120);
});
