// A small canvas line chart of the last minutes: a few series against wall-clock time.
export class Chart {
  constructor(canvas, series, windowMs) {
    this.canvas = canvas;
    this.series = series.map((s) => ({ ...s, points: [] }));
    this.windowMs = windowMs;
  }
  clear() { for (const s of this.series) s.points = []; }
  add(name, tMs, value) {
    const s = this.series.find((x) => x.name === name);
    if (!s || value === null || value === undefined || !Number.isFinite(value)) return;
    const pts = s.points;
    if (pts.length && tMs < pts[pts.length - 1][0]) return; // out of order: history is older
    pts.push([tMs, value]);
    const cut = tMs - this.windowMs;
    let i = 0;
    while (i < pts.length && pts[i][0] < cut) i++;
    if (i > 0) pts.splice(0, i);
  }
  draw(nowMs) {
    const c = this.canvas;
    const w = (c.width = c.clientWidth || c.width);
    const h = (c.height = c.clientHeight || c.height);
    const g = c.getContext('2d');
    g.clearRect(0, 0, w, h);
    const t0 = nowMs - this.windowMs;
    const pad = 4;
    let legendX = pad;
    g.font = '11px system-ui, sans-serif';
    for (const s of this.series) {
      const pts = s.points.filter((p) => p[0] >= t0);
      let lo = Infinity, hi = -Infinity;
      for (const p of pts) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }
      const last = pts.length ? pts[pts.length - 1][1] : null;
      g.fillStyle = s.color;
      const label = `${s.label} ${last === null ? '–' : last.toFixed(s.digits ?? 2)}${s.unit ?? ''}`;
      g.fillText(label, legendX, 12);
      legendX += g.measureText(label).width + 12;
      if (pts.length < 2) continue;
      if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
      g.strokeStyle = s.color;
      g.lineWidth = 1.5;
      g.beginPath();
      pts.forEach((p, i) => {
        const x = pad + ((p[0] - t0) / this.windowMs) * (w - 2 * pad);
        const y = h - pad - ((p[1] - lo) / (hi - lo)) * (h - 24);
        if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
      });
      g.stroke();
    }
    g.fillStyle = '#667';
    g.fillText(`last ${Math.round(this.windowMs / 60000)} min (each series scaled to its range)`, pad, h - 4);
  }
}
