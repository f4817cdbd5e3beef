// Tracking plots of one robot and one joint over the last WINDOW seconds of robot clock:
// q_ref against measured q, the tracking error, qd_ref and qdd_ref. Rows come from /trace (one per
// dispatcher tick) and from the state topic (live); a /trace answer replaces the live rows it covers.
import uPlot from 'uplot';

export const WINDOW = 10.0; // [s]
// History.push: no row added (not newer), a row that repeats the last values, a row that differs
export const ROW_NONE = 0, ROW_SAME = 1, ROW_MOVED = 2;
const SAME_EPS = 1e-7; // [rad, rad/s, rad/s²] far below what a plot shows

const same = (a, b) => a.length === b.length && a.every((v, i) => Math.abs(v - b[i]) <= SAME_EPS);

// Per robot: rows {t, q_ref, q, qd_ref, qdd_ref} sorted by t, the last WINDOW seconds.
export class History {
  constructor() { this.rows = []; }

  push(s) {
    const last = this.rows[this.rows.length - 1];
    if (last && s.time <= last.t + 1e-9) return ROW_NONE;
    const row = { t: s.time, q_ref: s.q_ref, q: s.q, qd_ref: s.qd_ref, qdd_ref: s.qdd_ref };
    this.rows.push(row);
    this._trim();
    const still = last && ['q_ref', 'q', 'qd_ref', 'qdd_ref'].every(k => same(row[k], last[k]));
    return still ? ROW_SAME : ROW_MOVED;
  }

  merge(tr) {
    const n = tr.t.length;
    if (!n) return false;
    const a = tr.t[0] - 1e-9, b = tr.t[n - 1] + 1e-9;
    const kept = this.rows.filter(r => r.t < a || r.t > b);
    const fresh = tr.t.map((t, i) => ({ t, q_ref: tr.q_ref[i], q: tr.q[i], qd_ref: tr.qd_ref[i], qdd_ref: tr.qdd_ref[i] }));
    this.rows = kept.concat(fresh).sort((x, y) => x.t - y.t);
    this._trim();
    return true;
  }

  _trim() {
    const n = this.rows.length;
    if (!n) return;
    const t0 = this.rows[n - 1].t - WINDOW;
    let i = 0;
    while (i < n && this.rows[i].t < t0) i++;
    if (i) this.rows.splice(0, i);
  }
}

// Width of a y axis [CSS px]: its widest tick label, the tick and the gap. A fixed width let long
// labels (e.g. "-0.0015" on the mrad axis) run into the axis title beside them.
function fitTicks(u, values, axisIdx, cycleNum) {
  const axis = u.axes[axisIdx];
  if (cycleNum > 1) return axis._size; // keep the size of the pass before: the layout converges
  const widest = (values || []).reduce((a, v) => (String(v).length > a.length ? String(v) : a), '');
  let size = axis.ticks.size + axis.gap + 4; // 4 px between the label and the title
  if (widest) {
    u.ctx.font = axis.font[0]; // scaled by the pixel ratio, as uPlot draws it
    size += u.ctx.measureText(widest).width / (uPlot.pxRatio || devicePixelRatio || 1);
  }
  return Math.max(40, Math.ceil(size));
}

function chart(el, title, series, unit, scale = 1) {
  const colours = ['#2f6fde', '#e07b00'];
  return new uPlot({
    title, width: el.clientWidth || 420, height: 150,
    scales: { x: { time: false } },
    legend: { live: false },
    cursor: { show: false },
    axes: [{ label: 't [s]', size: 30 },
      { label: unit, size: fitTicks, values: (u, splits) => splits.map(v => +(v * scale).toPrecision(3)) }],
    series: [{}, ...series.map((label, i) => ({ label, stroke: colours[i], width: 1.5, points: { show: false } }))],
  }, [[], ...series.map(() => [])], el);
}

export class Plots {
  constructor(els) {
    this.q = chart(els.q, 'position', ['q_ref', 'q'], 'rad');
    this.err = chart(els.err, 'tracking error q_ref − q', ['error'], 'mrad', 1e3); // data in rad
    this.qd = chart(els.qd, 'velocity reference', ['qd_ref'], 'rad/s');
    this.qdd = chart(els.qdd, 'acceleration reference', ['qdd_ref'], 'rad/s²');
    this.charts = [this.q, this.err, this.qd, this.qdd];
    this.robot = null;
    this.joint = 0;
    this.version = 0;
    // Resize only when the cell's width really changed: a chart that follows every callback can
    // feed its own size back through the layout and resize forever.
    let width = els.q.clientWidth;
    new ResizeObserver(() => {
      const w = els.q.clientWidth;
      if (!w || w === width) return;
      width = w;
      for (const [c, el] of [[this.q, els.q], [this.err, els.err], [this.qd, els.qd], [this.qdd, els.qdd]]) {
        c.setSize({ width: el.clientWidth || w, height: 150 });
      }
    }).observe(els.q);
  }

  draw(robot, joint, history) {
    const j = joint, rows = history.rows;
    const t = rows.map(r => r.t);
    this.q.setData([t, rows.map(r => r.q_ref[j]), rows.map(r => r.q[j])]);
    this.err.setData([t, rows.map(r => r.q_ref[j] - r.q[j])]);
    this.qd.setData([t, rows.map(r => r.qd_ref[j])]);
    this.qdd.setData([t, rows.map(r => r.qdd_ref[j])]);
    this.robot = robot; this.joint = j; this.version++;
  }

  // What is plotted, exactly as the charts hold it (for tests and for anyone curious).
  data() {
    return {
      robot: this.robot, joint: this.joint, version: this.version,
      t: Array.from(this.q.data[0]), q_ref: Array.from(this.q.data[1]), q: Array.from(this.q.data[2]),
      error: Array.from(this.err.data[1]), qd_ref: Array.from(this.qd.data[1]), qdd_ref: Array.from(this.qdd.data[1]),
    };
  }
}
