// The page's charts: uPlot (npm, pinned in package.json, served from node_modules at
// /vendor/uplot like three.js). Each chart has a time axis and one value axis per unit, with
// the unit in the axis label; tolerance bands are drawn as dashed lines at ±tolerance, a limit
// as a dashed line; a jump in time longer than the chart's gapS is drawn as a gap (a null
// point between, spanGaps off), never bridged by a line.
import uPlot from 'uplot';

const AXIS = { stroke: '#aab4c0', grid: { stroke: '#3a4048', width: 1 }, ticks: { stroke: '#3a4048', width: 1 } };

// the plot area: the chart's box less its title and legend (uPlot's height is the canvas')
const TITLE_LEGEND_PX = 46;
const plotHeight = (el) => Math.max(80, (el.clientHeight || 200) - TITLE_LEGEND_PX);

class One {
  constructor(spec, windowS) {
    this.spec = spec;
    this.windowS = windowS;
    this.t = [];
    this.cols = spec.series.map(() => []);
    const units = [...new Set(spec.series.map((s) => s.unit || spec.unit))];
    this.units = units;
    const series = [{ label: 'time' }];
    for (const s of spec.series) {
      const unit = s.unit || spec.unit;
      series.push({ label: `${s.label} (${unit})`, stroke: s.color, width: 1.5, scale: unit, spanGaps: false,
        value: (u, v) => (v === null || v === undefined ? '–' : v.toFixed(unit === 'A' ? 0 : 3)) });
    }
    // tolerance bands and limits: dashed constant lines
    this.extra = [];
    for (const tol of spec.bands || []) {
      for (const sign of [1, -1]) {
        this.extra.push(sign * tol);
        series.push({ label: `${sign > 0 ? '+' : '−'}tol ${tol} ${spec.unit}`, stroke: '#7d8590', dash: [6, 4], width: 1, scale: spec.unit, points: { show: false } });
      }
    }
    for (const s of spec.series) {
      if (s.limit === undefined) continue;
      this.extra.push(s.limit);
      series.push({ label: `limit ${s.limit} ${s.unit}`, stroke: '#7d8590', dash: [6, 4], width: 1, scale: s.unit, points: { show: false } });
    }
    // time: the chart's whole window, hh:mm:ss UTC (one line; empty where no data yet)
    const axes = [{ ...AXIS, label: 'time (UTC)', labelSize: 14, size: 34, space: 70,
      values: (u, vals) => vals.map((v) => new Date(v * 1000).toISOString().substring(11, 19)) }];
    units.forEach((unit, i) => {
      const first = spec.series.find((s) => (s.unit || spec.unit) === unit);
      const name = first.axisLabel || spec.axisLabel || first.label;
      axes.push({ ...AXIS, scale: unit, side: i === 0 ? 3 : 1, label: `${name} (${unit})`, labelSize: 14, size: 46,
        grid: i === 0 ? AXIS.grid : { show: false } });
    });
    this.xr = [Date.now() / 1000 - windowS, Date.now() / 1000];
    const scales = { x: { time: true, range: () => this.xr } };
    for (const unit of units) scales[unit] = { auto: true };
    const el = spec.el;
    this.opts = { title: spec.title, width: Math.max(200, el.clientWidth || 400), height: plotHeight(el),
      series, axes, scales, legend: { show: true, live: false }, cursor: { show: true, drag: { x: false, y: false } } };
    this.plot = new uPlot(this.opts, [[], ...series.slice(1).map(() => [])], el);
    // the legend names the measured series only (the dashed lines are labelled by the axis
    // ticks and the title)
    [...this.plot.root.querySelectorAll('.u-legend .u-series')].forEach((row, i) => { if (i > spec.series.length) row.style.display = 'none'; });
  }

  // points are kept in time order (history arriving after live data is merged in); gaps
  // are found when drawing
  add(t, values) {
    const ts = this.t;
    let i = ts.length;
    if (i && t <= ts[i - 1]) {
      let lo = 0, hi = i;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (ts[mid] < t) lo = mid + 1; else hi = mid; }
      if (ts[lo] === t) return; // already there
      i = lo;
    }
    ts.splice(i, 0, t);
    values.forEach((v, k) => this.cols[k].splice(i, 0, v === undefined ? null : v));
    const cut = ts[ts.length - 1] - this.windowS;
    let n = 0;
    while (n < ts.length && ts[n] < cut) n++;
    if (n > 0) { ts.splice(0, n); for (const c of this.cols) c.splice(0, n); }
  }

  // the data with a null point in every jump longer than gapS (spanGaps off: a gap)
  withGaps() {
    const t = [], cols = this.cols.map(() => []);
    for (let i = 0; i < this.t.length; i++) {
      if (i && this.t[i] - this.t[i - 1] > this.spec.gapS) {
        t.push((this.t[i] + this.t[i - 1]) / 2);
        for (const c of cols) c.push(null);
      }
      t.push(this.t[i]);
      this.cols.forEach((c, k) => cols[k].push(c[i]));
    }
    // a gap is a run of empty points: one inserted for a jump, or a sample with no values
    // (plc-collector's outage sample: the link was lost, however briefly)
    let gaps = 0;
    for (let i = 0; i < t.length; i++) {
      const empty = cols.every((c) => c[i] === null);
      if (empty && (i === 0 || !cols.every((c) => c[i - 1] === null))) gaps++;
    }
    this.gaps = gaps;
    return [t, cols];
  }

  clear() { this.t = []; this.cols = this.cols.map(() => []); }

  draw(nowS) {
    const el = this.spec.el;
    const end = Math.max(nowS, this.t.length ? this.t[this.t.length - 1] : 0);
    this.xr = [end - this.windowS, end];
    const w = Math.max(200, el.clientWidth), h = plotHeight(el);
    if (w !== this.plot.width || h !== this.plot.height) this.plot.setSize({ width: w, height: h });
    const [t, cols] = this.withGaps();
    const data = [t, ...cols, ...this.extra.map((x) => t.map(() => x))];
    this.plot.setData(data);
  }
}

export class Charts {
  constructor(windowS, specs) {
    this.charts = Object.fromEntries(specs.map((s) => [s.id, new One(s, windowS)]));
  }
  add(id, t, values) { this.charts[id].add(t, values); }
  clear() { for (const c of Object.values(this.charts)) c.clear(); }
  // nowS: the data's time now (the newest the page knows), the right end of every chart
  draw(nowS) { for (const c of Object.values(this.charts)) c.draw(nowS); }
  // every chart's axis labels (the tests read the units from them)
  // the gaps drawn in each chart (at its last draw)
  gaps() { return Object.fromEntries(Object.entries(this.charts).map(([id, c]) => [id, c.gaps || 0])); }
  axes() { return Object.fromEntries(Object.entries(this.charts).map(([id, c]) => [id, c.plot.axes.map((a) => a.label)])); }
}
