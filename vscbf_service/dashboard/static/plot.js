// TimePlot: a small time-series plot on a <canvas>, written for this page (no library).
// x is the service's time [s], drawn relative to the newest sample; y scales itself.
// Long series are reduced to a min/max pair per pixel column before drawing, so the
// cost of a frame is bounded by the canvas width, not by the samples held.
"use strict";

class TimePlot {
  // opts: title, unit, zeroLine (draw y = 0 and keep it in range), zeroLabel, minSpan
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.opts = Object.assign({ title: "", unit: "", zeroLine: false, zeroLabel: "0", minSpan: 1e-9,
      legend: true }, opts || {});
    this.frames = 0;
  }

  static niceStep(span, count) {
    const raw = span / Math.max(1, count);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const f = raw / mag;
    return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
  }

  static format(v, step) {
    const digits = Math.max(0, Math.min(6, -Math.floor(Math.log10(step) + 1e-9)));
    return v.toFixed(digits);
  }

  // Reduce (xs, ys) within [x0, x1] to at most two points per pixel column; null breaks the line.
  static reduce(xs, ys, x0, x1, width) {
    const out = [];
    const n = xs.length;
    if (n <= 2 * width) {
      for (let i = 0; i < n; i++) if (xs[i] >= x0) out.push([xs[i], ys[i]]);
      return out;
    }
    const scale = width / (x1 - x0);
    let col = null, lo = null, hi = null, sawNull = false;
    const flush = () => {
      if (col === null) return;
      if (lo !== null) {
        if (lo[0] <= hi[0]) { out.push(lo); if (hi !== lo) out.push(hi); }
        else { out.push(hi); out.push(lo); }
      }
      if (sawNull) out.push([out.length ? out[out.length - 1][0] : x0, null]);
    };
    for (let i = 0; i < n; i++) {
      const x = xs[i];
      if (x < x0) continue;
      const c = Math.floor((x - x0) * scale);
      if (c !== col) { flush(); col = c; lo = hi = null; sawNull = false; }
      const y = ys[i];
      if (y === null || y === undefined) { sawNull = true; continue; }
      if (lo === null || y < lo[1]) lo = [x, y];
      if (hi === null || y > hi[1]) hi = [x, y];
    }
    flush();
    return out;
  }

  // series: [{name, color, dash, xs, ys}]; tEnd: newest time [s]; windowS: span shown [s]
  draw(series, tEnd, windowS) {
    const canvas = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const cssW = Math.max(50, canvas.clientWidth), cssH = Math.max(40, canvas.clientHeight);
    if (canvas.width !== Math.round(cssW * dpr) || canvas.height !== Math.round(cssH * dpr)) {
      canvas.width = Math.round(cssW * dpr);
      canvas.height = Math.round(cssH * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, cssW, cssH);
    ctx.font = "11px 'DejaVu Sans', sans-serif";
    const left = 52, right = 8, top = 18, bottom = 18;
    const w = cssW - left - right, h = cssH - top - bottom;
    const x1 = tEnd === null ? 0 : tEnd, x0 = x1 - windowS;

    const reduced = series.map((s) => TimePlot.reduce(s.xs, s.ys, x0, x1, Math.max(10, w)));
    let ymin = Infinity, ymax = -Infinity, points = 0;
    for (const pts of reduced) for (const p of pts) {
      if (p[1] === null) continue;
      points++;
      if (p[1] < ymin) ymin = p[1];
      if (p[1] > ymax) ymax = p[1];
    }
    if (this.opts.zeroLine) { ymin = Math.min(ymin, 0); ymax = Math.max(ymax, 0); }
    if (!isFinite(ymin)) { ymin = -1; ymax = 1; }
    let span = ymax - ymin;
    if (span < this.opts.minSpan) { const mid = (ymax + ymin) / 2; span = this.opts.minSpan;
      ymin = mid - span / 2; ymax = mid + span / 2; }
    ymin -= 0.08 * span; ymax += 0.08 * span;
    const X = (x) => left + ((x - x0) / windowS) * w;
    const Y = (y) => top + (1 - (y - ymin) / (ymax - ymin)) * h;

    // grid and ticks
    ctx.strokeStyle = "#2c323b"; ctx.fillStyle = "#8a96a3"; ctx.lineWidth = 1;
    const ystep = TimePlot.niceStep(ymax - ymin, Math.max(2, Math.floor(h / 28)));
    ctx.textAlign = "right"; ctx.textBaseline = "middle";
    for (let v = Math.ceil(ymin / ystep) * ystep; v <= ymax; v += ystep) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + w, y); ctx.stroke();
      ctx.fillText(TimePlot.format(v, ystep), left - 4, y);
    }
    const xstep = TimePlot.niceStep(windowS, Math.max(2, Math.floor(w / 70)));
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    for (let d = 0; d <= windowS + 1e-9; d += xstep) {
      const x = Math.round(X(x1 - d)) + 0.5;
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + h); ctx.stroke();
      ctx.fillText(d === 0 ? "0" : "-" + TimePlot.format(d, xstep) + " s", x, top + h + 3);
    }
    // title
    ctx.textAlign = "left"; ctx.textBaseline = "top"; ctx.fillStyle = "#dde3ea";
    ctx.fillText(this.opts.title + (this.opts.unit ? " [" + this.opts.unit + "]" : ""), left, 2);

    // zero line
    if (this.opts.zeroLine) {
      const y = Math.round(Y(0)) + 0.5;
      ctx.save(); ctx.strokeStyle = "#d0433b"; ctx.lineWidth = 1.5; ctx.setLineDash([6, 4]);
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + w, y); ctx.stroke(); ctx.restore();
      ctx.fillStyle = "#d0433b"; ctx.textAlign = "right"; ctx.textBaseline = "bottom";
      ctx.fillText(this.opts.zeroLabel, left + w, y - 2);
    }

    // series
    ctx.save();
    ctx.beginPath(); ctx.rect(left, top, w, h); ctx.clip();
    reduced.forEach((pts, k) => {
      const s = series[k];
      ctx.strokeStyle = s.color; ctx.lineWidth = s.width || 1.5; ctx.setLineDash(s.dash || []);
      ctx.beginPath();
      let pen = false;
      for (const p of pts) {
        if (p[1] === null) { pen = false; continue; }
        const x = X(p[0]), y = Y(p[1]);
        if (pen) ctx.lineTo(x, y); else { ctx.moveTo(x, y); pen = true; }
      }
      ctx.stroke();
    });
    ctx.restore();

    // legend
    if (this.opts.legend && series.length) {
      ctx.textAlign = "right"; ctx.textBaseline = "top";
      let x = left + w;
      for (let k = series.length - 1; k >= 0; k--) {
        const s = series[k];
        const label = s.name;
        ctx.fillStyle = s.color;
        ctx.fillText(label, x, 2);
        x -= ctx.measureText(label).width + 10;
      }
    }
    if (!points) {
      ctx.fillStyle = "#8a96a3"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText("no data", left + w / 2, top + h / 2);
    }
    this.frames++;
    canvas.dataset.frames = String(this.frames);
    canvas.dataset.lastT = tEnd === null ? "" : String(tEnd);
    canvas.dataset.points = String(points);
  }
}

window.TimePlot = TimePlot;
