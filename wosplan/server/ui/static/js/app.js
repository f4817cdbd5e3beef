// The dashboard: talks to the daemon only through its public API (HTTP /v1, the WebSocket /v1/ws
// and /metrics), with the token when the daemon has one. Rates are modest on purpose: one `state`
// subscription for all robots at STATE_HZ, /metrics every METRICS_S, /trace only on demand.
//
// A page must not slow the daemon it watches, which may share its cores with the browser. Messages
// only update the data (state, plot history, status records, the TCP trail); everything visible
// (text, 3D scene, plots) changes in one animation frame at most frameHz() times a second, and only
// when something changed, so the compositor draws a few frames a second instead of one per message.
// In a headless or GPU-less browser every frame is drawn in software on the CPU, in bursts that
// take both cores of a small machine: there the page draws 3 frames a second, with a GPU 10.
import { Scene, COLOURS } from './scene.js';
import { History, Plots, WINDOW, ROW_NONE, ROW_MOVED } from './plots.js';

const params = new URLSearchParams(location.search);
// [Hz] of wall time: the live plots' resolution until /trace brings every tick of a finished
// motion; more than the frame rate would buy the 3D view nothing
const STATE_HZ = Number(params.get('rate')) || 10;
const HIDDEN_HZ = 1; // [Hz] state rate while the tab is hidden: faults and the clock stay current
// batched state subscription (one frame per period, motion events inside); ?batch=0: one frame per
// robot per period and one per event, as a plain client gets them (for comparison)
const BATCH = params.get('batch') !== '0';
const FRAME_HZ = Number(params.get('fps')) || 0; // [1/s] page frames while something changes; 0: auto
const frameHz = () => FRAME_HZ || (scene && !scene.software ? 10 : 3);
const PLOT_HZ = 2; // [1/s] plot redraws at most (the data plotted is every row received)
// [1/s] 3D renders at most while robots move; 0: auto. With software WebGL a render costs ~20 ms of
// CPU on every core at once (SwiftShader's pixels and its threads, hardly its draw calls): there
// the arms move at 1.5 frames a second while text and plots keep their rates; with a GPU at 10.
const SCENE_FPS = Number(params.get('fps3d')) || 0;
const sceneHz = () => SCENE_FPS || (scene && !scene.software ? 10 : 1.5);
// [s] between redraws of what only the clock changes: the time text, and plots whose new rows repeat
// the last values (a still robot). An idle cell then draws a frame a second, not frameHz().
const STILL_S = 1.0, PLOT_STILL_S = 5.0;
// [ms] how early the 3D view's or the plots' turn may come and still count (timer jitter), not more:
// a turn waits for the next page frame, and a frame that came for something else must not raise its rate
const turnSlack = () => 125 / frameHz();
const PATH_QUIET_S = 0.5; // [s] the exact path of a finished motion is fetched once no new one began
const METRICS_S = 2.0;
const TOKEN_KEY = 'wosplan-token';
const TERMINAL = new Set(['succeeded', 'cancelled', 'aborted']);

const $ = sel => document.querySelector(sel);
const el = (tag, attrs = {}, text = '') => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
};

const stats = { since: performance.now(), wsBytes: 0, wsFrames: 0, httpBytes: 0, httpRequests: 0 };
let token = sessionStorage.getItem(TOKEN_KEY);
let robots = [];           // /v1/robots entries
const state = {};          // robot id -> latest state
const history = {};        // robot id -> History
const robotStatus = {};    // robot id -> {motion: {id, status}, fault, reason, events: []}
const motionStatus = new Map(); // motion id -> status, the last MOTIONS_KEPT (a teleop stream makes 25/s)
const MOTIONS_KEPT = 1000;
let lastMove = null;       // {robot, motion_id, status}
let selected = null, joint = 0, plotDirty = false, plotStill = false;
let scene = null, plots = null, ws = null, sceneReady = false, started = false, lockstep = false;
let stateRate = null;      // the state rate the daemon confirmed [Hz]
const pathJobs = {};       // robot id -> {running, next, timer}
const dirty = { poses: new Set(), status: new Set(), time: false };
const frames = { page: 0, plots: 0 }; // drawn so far (for tests and the curious)
let frameAt = Infinity, frameTimer = null, rafDue = false;
let lastFrame = -Infinity, lastPlot = -Infinity, hiddenAt = null;

class DaemonError extends Error {
  constructor(status, err) {
    super(err.message);
    this.status = status; this.code = err.code; this.details = err.details || {};
  }
}

function headers() { return token ? { Authorization: `Bearer ${token}` } : {}; }

async function request(method, path, body, asText = false) {
  const init = { method, headers: headers() };
  if (body !== undefined) { init.headers['Content-Type'] = 'application/json'; init.body = JSON.stringify(body); }
  let res;
  try { res = await fetch(path, init); } catch (e) {
    throw new DaemonError(0, { code: 'unreachable_daemon', message: `the daemon did not answer ${method} ${path} (${e.message})` });
  }
  const text = await res.text();
  stats.httpBytes += text.length; stats.httpRequests++;
  if (!res.ok) {
    let err;
    try { err = JSON.parse(text).error; } catch { err = null; }
    throw new DaemonError(res.status, err || { code: `http_${res.status}`, message: text || res.statusText });
  }
  return asText ? text : JSON.parse(text);
}

// The daemon's error message, as it sent it.
function showError(e) {
  const box = $('#message');
  box.textContent = e instanceof DaemonError ? `${e.code}: ${e.message}` : String(e.message || e);
  box.hidden = false;
}
function clearError() { $('#message').hidden = true; $('#message').textContent = ''; }
// What the user did: its error replaces the message, its success clears it.
async function act(fn) {
  try { const out = await fn(); clearError(); return out; } catch (e) { showError(e); return null; }
}
// Work of the page's own (polls, look-ups): an error shows, a success leaves the message alone,
// so the answer to the user's last action stays until their next one.
async function background(fn) {
  try { return await fn(); } catch (e) { showError(e); return null; }
}

// -- start-up and the token ------------------------------------------------------------------------
function askToken(e, tried) {
  const form = $('#token-form');
  $('#token-message').textContent = tried
    ? `The daemon refused this token. It said: ${e.message}`
    : `This daemon needs a token. It said: ${e.message}`;
  form.hidden = false;
  $('#main').hidden = true;
  $('#connection').textContent = 'token needed';
  $('#connection').className = 'pill bad';
  $('#token-input').focus();
}

$('#token-form').addEventListener('submit', ev => {
  ev.preventDefault();
  token = $('#token-input').value.trim();
  sessionStorage.setItem(TOKEN_KEY, token);
  start(true);
});

async function start(tried = false) {
  try {
    robots = (await request('GET', '/v1/robots')).robots;
  } catch (e) {
    if (e.status === 401) { sessionStorage.removeItem(TOKEN_KEY); askToken(e, tried); return; }
    showError(e);
    return;
  }
  $('#token-form').hidden = true;
  $('#main').hidden = false;
  if (started) return;
  started = true;
  buildUi();
  connect();
  background(async () => {
    const sim = await request('GET', '/v1/sim');
    lockstep = sim.clock === 'lockstep';
    $('#clock').textContent = `${sim.clock} clock`;
    $('#advance-row').hidden = !lockstep;
  });
  pollMetrics();
  setInterval(pollMetrics, METRICS_S * 1000);
  document.addEventListener('visibilitychange', onVisibility);
  loadScene();
  selectRobot(robots[0].id);
}

function buildUi() {
  const list = $('#robots'), select = $('#robot-select');
  robots.forEach((r, i) => {
    history[r.id] = new History();
    robotStatus[r.id] = { motion: null, fault: null, reason: null, events: [] };
    const li = el('li', { 'data-robot': r.id, style: `--c: ${COLOURS[i % COLOURS.length]}` });
    li.append(el('b', {}, r.id), ` ${r.model} · ${r.dof} joints · ${r.control_hz} Hz${r.gripper ? ' · ' + r.gripper : ''}`);
    li.append(el('div', { class: 'motion' }, 'no motion yet'), el('div', { class: 'fault' }), el('div', { class: 'events' }));
    list.append(li);
    select.append(el('option', { value: r.id }, r.id));
  });
  select.addEventListener('change', () => selectRobot(select.value));
  $('#joint-select').addEventListener('change', () => { joint = Number($('#joint-select').value); drawPlots(); });
  for (const b of document.querySelectorAll('[data-jog]')) b.addEventListener('click', () => jog(b.dataset.jog));
  $('#stop').addEventListener('click', () => act(async () => noteMove(await request('POST', `/v1/robots/${selected}/stop`))));
  $('#gripper-open').addEventListener('click', () => gripper('open'));
  $('#gripper-close').addEventListener('click', () => gripper('close'));
  $('#advance').addEventListener('click', advance);
  plots = new Plots({ q: $('#plot-q'), err: $('#plot-err'), qd: $('#plot-qd'), qdd: $('#plot-qdd') });
}

function selectRobot(id) {
  selected = id;
  $('#robot-select').value = id;
  const r = robots.find(x => x.id === id);
  const js = $('#joint-select');
  js.replaceChildren(...r.joint_names.map((n, i) => el('option', { value: i }, `${i + 1}: ${n}`)));
  joint = Math.min(joint, r.dof - 1);
  js.value = joint;
  $('#plot-robot').textContent = id;
  drawPlots();
  refreshTrace(id, WINDOW);
}

// -- one frame for everything visible ----------------------------------------------------------------
// Ask for a frame no sooner than `at` (performance.now() [ms]; default: frameHz() after the last);
// changes until then share it, and an earlier request brings it forward. requestAnimationFrame
// does not run while hidden.
function requestFrame(at = lastFrame + 1000 / frameHz()) {
  if (rafDue || at >= frameAt) return;
  clearTimeout(frameTimer);
  frameAt = at;
  frameTimer = setTimeout(() => { rafDue = true; requestAnimationFrame(frame); }, Math.max(0, at - performance.now()));
}

function frame(now) {
  rafDue = false; frameAt = Infinity;
  if (document.hidden) return; // onVisibility asks again
  lastFrame = now;
  frames.page++;
  if (scene && (dirty.poses.size || scene.dirty)) {
    // in step with the page's frames (every other one with software WebGL), adding none of its own
    const due = scene.lastRender + 1000 / sceneHz() - turnSlack();
    if (now >= due) {
      for (const id of dirty.poses) {
        const s = state[id];
        scene.setJoints(id, s.q, s.gripper ? s.gripper.width : 0);
      }
      dirty.poses.clear();
      scene.update(now);
    } else {
      requestFrame(Math.max(due, now + 1000 / frameHz())); // a later frame draws the latest poses
    }
  }
  for (const id of dirty.status) renderStatus(id);
  dirty.status.clear();
  if (dirty.time) {
    dirty.time = false;
    const t = Math.max(...Object.values(state).map(x => x.time));
    setText($('#sim-time'), `t = ${t.toFixed(2)} s`);
  }
  if (plotDirty) {
    // as the 3D view: in step with the page's frames, adding none
    const due = lastPlot + (plotStill ? 1000 * PLOT_STILL_S : 1000 / PLOT_HZ) - turnSlack();
    if (now >= due) drawPlots();
    else requestFrame(Math.max(due, now + 1000 / frameHz())); // the plots' turn comes in a later frame
  }
}

function setText(node, text) { if (node.textContent !== text) node.textContent = text; } // no reflow if equal

// Hidden: the state topic drops to HIDDEN_HZ and nothing is drawn; back in view, /trace fills the
// plots over the hidden span at the tick rate, then the state topic resumes at STATE_HZ.
function onVisibility() {
  const t = () => Math.max(0, ...Object.values(state).map(x => x.time));
  if (document.hidden) {
    hiddenAt = t();
    subscribeState(HIDDEN_HZ);
    return;
  }
  subscribeState(STATE_HZ);
  if (hiddenAt !== null && selected) refreshTrace(selected, Math.min(t() - hiddenAt + 0.1, WINDOW));
  hiddenAt = null;
  pollMetrics();
  requestFrame();
}

// -- WebSocket: state and motion topics --------------------------------------------------------------
// Batched: one frame per period with every robot's state and the motion events since the last one
// (a few frames a second instead of one per robot per period and one per event; each frame costs
// the browser and the daemon's event loop a wake-up). Status from events shows up to 1/rate later.
function subscribeState(rate) {
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify({ id: 'sub-state', type: 'subscribe', payload: { topic: 'state', rate_hz: rate, batch: BATCH } }));
  }
}

function onFrame(msg) {
  if (msg.topic === 'state') onState(msg.robot_id, msg.data);
  else if (msg.topic === 'motion') onMotion(msg.robot_id, msg.data);
}

function connect() {
  const q = token ? `?token=${encodeURIComponent(token)}` : '';
  ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/v1/ws${q}`);
  ws.onopen = () => {
    $('#connection').textContent = 'live'; $('#connection').className = 'pill ok';
    subscribeState(document.hidden ? HIDDEN_HZ : STATE_HZ);
    ws.send(JSON.stringify({ id: 'sub-motion', type: 'subscribe', payload: { topic: 'motion' } }));
  };
  ws.onmessage = ev => {
    stats.wsBytes += ev.data.length; stats.wsFrames++;
    const msg = JSON.parse(ev.data);
    if (msg.topic === 'batch') msg.frames.forEach(onFrame);
    else if (msg.topic) onFrame(msg);
    else if (msg.ok === false) showError(new DaemonError(0, msg.error));
    else if (msg.id === 'sub-state') stateRate = msg.result.rate_hz;
  };
  ws.onclose = () => {
    $('#connection').textContent = 'disconnected'; $('#connection').className = 'pill bad';
    setTimeout(connect, 2000);
  };
}

// Data only: what is visible changes in the next frame; a state that changes nothing but the clock
// (an idle robot's) asks for one only STILL_S after the last.
function onState(id, s) {
  const prev = state[id];
  state[id] = s;
  let changed = false;
  const added = history[id] ? history[id].push(s) : ROW_NONE;
  if (added !== ROW_NONE && id === selected) {
    if (!plotDirty) plotStill = true;
    plotDirty = true;
    if (added === ROW_MOVED) { plotStill = false; changed = true; }
  }
  if (scene && s.motion && s.motion.status === 'active' && scene.addTrailPoint(id, s.motion.id, s.pose)) changed = true;
  if (!scene || scene.moved(id, s.q, s.gripper ? s.gripper.width : 0)) { dirty.poses.add(id); changed = true; }
  const st = robotStatus[id];
  if (st && s.motion && !motionStatus.has(s.motion.id)) setMotion(id, s.motion.id, s.motion.status);
  const fault = s.fault == null ? null : JSON.stringify(s.fault); // a new object every frame
  if (st && fault !== st.fault) { st.fault = fault; dirty.status.add(id); changed = true; }
  // A paused clock (lockstep, between advances) repeats the same state: then nothing is drawn.
  const ticked = !prev || s.time !== prev.time;
  if (ticked) dirty.time = true;
  if (changed) requestFrame();
  else if (ticked) requestFrame(lastFrame + 1000 * STILL_S);
}

function onMotion(id, ev) {
  setMotion(id, ev.id, ev.status);
  const st = robotStatus[id];
  st.events.unshift(`${ev.id} ${ev.status}`);
  st.events.length = Math.min(st.events.length, 5);
  if (ev.status === 'aborted') {
    background(async () => {
      st.reason = (await request('GET', `/v1/robots/${id}/motions/${ev.id}`)).reason || null;
      dirty.status.add(id); requestFrame();
    });
  }
  if (TERMINAL.has(ev.status)) drawFinishedPath(id, ev.id);
  else if (ev.status === 'active') quietPath(id);
}

function setMotion(id, mid, status) {
  motionStatus.delete(mid); // re-inserted last: the oldest go first
  motionStatus.set(mid, status);
  if (motionStatus.size > MOTIONS_KEPT) motionStatus.delete(motionStatus.keys().next().value);
  const st = robotStatus[id];
  if (st) { st.motion = { id: mid, status }; dirty.status.add(id); requestFrame(); }
  // a move sent from this page: its outcome shows at once (a few per click)
  if (lastMove && lastMove.motion_id === mid) { lastMove.status = status; renderLastMove(); }
}

function renderStatus(id) {
  const st = robotStatus[id], li = document.querySelector(`#robots li[data-robot="${id}"]`);
  if (!li) return;
  const m = li.querySelector('.motion');
  if (st.motion && m.dataset.shown !== `${st.motion.id} ${st.motion.status}`) {
    m.dataset.shown = `${st.motion.id} ${st.motion.status}`;
    m.replaceChildren('motion ', el('span', { class: `status-${st.motion.status}` }, m.dataset.shown));
  }
  const f = st.fault === null ? null : JSON.parse(st.fault);
  const fault = f ? `fault: ${typeof f === 'string' ? f : st.fault}` : '';
  setText(li.querySelector('.fault'), [fault, st.reason ? `last abort: ${st.reason}` : ''].filter(Boolean).join(' · '));
  setText(li.querySelector('.events'), st.events.join(' · '));
}

function renderLastMove() {
  $('#last-move').replaceChildren(lastMove
    ? el('span', { class: `status-${lastMove.status}`, 'data-motion': lastMove.motion_id }, `${lastMove.motion_id} ${lastMove.status}`)
    : '–');
}

function noteMove(ans) {
  lastMove = { robot: selected, motion_id: ans.motion_id, status: motionStatus.get(ans.motion_id) || 'active' };
  renderLastMove();
  return ans;
}

// -- control panel ----------------------------------------------------------------------------------
function jog(dir) {
  return act(async () => {
    const s = state[selected];
    if (!s) throw new Error(`no state of ${selected} yet`);
    const pose = s.pose.slice();
    pose['xyz'.indexOf(dir[1])] += (dir[0] === '-' ? -1 : 1) * Number($('#jog-step').value);
    const body = { waypoints: [{ pose, duration: Number($('#jog-duration').value) }] };
    return noteMove(await request('POST', `/v1/robots/${selected}/rt-move-cartesian`, body));
  });
}

function gripper(action) {
  const id = selected;
  $('#last-move').textContent = `gripper ${action}… (answers once the fingers stop)`;
  return act(async () => {
    let ans;
    try {
      ans = await request('POST', `/v1/robots/${id}/gripper`, { action });
    } catch (e) {
      $('#last-move').textContent = `gripper ${action}: refused (the message says why)`;
      throw e;
    }
    $('#last-move').textContent = `gripper ${ans.action}: width ${ans.width.toFixed(4)} m${ans.grasped ? ', grasped' : ''}`;
  });
}

function advance() {
  const seconds = Number($('#advance-seconds').value);
  return act(async () => {
    const ans = await request('POST', '/v1/sim/advance', { seconds });
    $('#sim-time').textContent = `t = ${ans.time.toFixed(2)} s`;
    await refreshTrace(selected, Math.min(seconds + 0.05, WINDOW));
  });
}

// -- /trace: history for the plots and the path of finished motions --------------------------------
async function refreshTrace(id, last) {
  await background(async () => {
    const tr = await request('GET', `/v1/robots/${id}/trace?last=${last}`);
    if (history[id].merge(tr) && id === selected) { plotDirty = true; plotStill = false; requestFrame(); }
  });
}

function drawPlots() {
  plotDirty = false; plotStill = false;
  lastPlot = performance.now();
  frames.plots++;
  if (plots && selected) plots.draw(selected, joint, history[selected]);
}

// The exact path of a finished motion, once PATH_QUIET_S passed without a new one on that robot
// (a stream of preempting moves, as in teleoperation, costs no request per move; its live trail
// shows meanwhile). One job per robot at a time; a later motion replaces the queued one.
function quietPath(id) {
  const job = pathJobs[id];
  if (job) { clearTimeout(job.timer); job.timer = null; job.next = null; }
}

function drawFinishedPath(id, mid) {
  const job = pathJobs[id] || (pathJobs[id] = { running: false, again: false, next: null, timer: null });
  job.next = mid;
  clearTimeout(job.timer);
  job.timer = setTimeout(() => { job.timer = null; runPathJob(id, job); }, PATH_QUIET_S * 1000);
}

function runPathJob(id, job) {
  if (job.running) { job.again = true; return; }
  job.running = true;
  (async () => {
    while (job.next && !job.timer) { // a pending timer: not quiet yet, it runs the job again
      const m = job.next; job.next = null;
      await background(async () => {
        const info = await request('GET', `/v1/robots/${id}/motions/${m}`);
        const now = state[id] ? state[id].time : info.start_time + info.duration;
        const last = Math.min(60, Math.max(now - info.start_time, 0) + 0.05);
        const tr = await request('GET', `/v1/robots/${id}/trace?last=${last}`);
        const end = info.start_time + info.duration + 1e-9;
        const rows = tr.q_ref.filter((_, i) => tr.t[i] >= info.start_time - 1e-9 && tr.t[i] <= end);
        if (scene && sceneReady) scene.setPathFromJoints(id, m, rows);
        if (history[id].merge(tr) && id === selected) { plotDirty = true; plotStill = false; }
        requestFrame();
      });
    }
    job.running = false;
    if (job.again) { job.again = false; runPathJob(id, job); }
  })();
}

// -- 3D scene -------------------------------------------------------------------------------------
async function loadScene() {
  await background(async () => {
    scene = new Scene($('#scene'));
    if (params.get('meshes')) scene.setDetailed(params.get('meshes') === 'detailed');
    const box = $('#detail');
    box.checked = scene.detailed;
    box.addEventListener('change', () => scene.setDetailed(box.checked));
    const entries = (await request('GET', '/v1/ui/scene')).robots;
    await Promise.all(entries.map((e, i) => scene.addRobot(e, headers(), COLOURS[i % COLOURS.length])));
    for (const id of Object.keys(state)) dirty.poses.add(id);
    requestFrame();
    sceneReady = true;
    $('#scene-status').textContent = `${entries.length} robots · drag to orbit, wheel to zoom`;
  });
}

// -- /metrics: dispatcher lateness and missed ticks ------------------------------------------------
function parseMetrics(text) {
  const out = {};
  for (const line of text.split('\n')) {
    const m = /^(\w+)\{([^}]*)\}\s+(\S+)$/.exec(line);
    if (!m) continue;
    const labels = Object.fromEntries([...m[2].matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)].map(x => [x[1], x[2]]));
    if (!labels.robot) continue;
    const r = out[labels.robot] || (out[labels.robot] = { buckets: [] });
    const v = Number(m[3]);
    if (m[1] === 'wosplan_tick_lateness_seconds_bucket') r.buckets.push([labels.le === '+Inf' ? Infinity : Number(labels.le), v]);
    else if (m[1] === 'wosplan_tick_lateness_seconds_sum') r.sum = v;
    else if (m[1] === 'wosplan_tick_lateness_seconds_count') r.count = v;
    else if (m[1] === 'wosplan_dispatcher_ticks_total') r.ticks = v;
    else if (m[1] === 'wosplan_missed_ticks_total') r.missed = v;
    else if (m[1] === 'wosplan_late_offers_total') r.lateOffers = v;
  }
  return out;
}

function p99Bound(r) { // the smallest bucket bound holding 99 % of the ticks (Prometheus buckets are cumulative)
  const b = r.buckets.slice().sort((x, y) => x[0] - y[0]);
  const total = r.count || (b.length ? b[b.length - 1][1] : 0);
  if (!total) return null;
  const hit = b.find(([, c]) => c >= 0.99 * total);
  return hit ? hit[0] : null;
}

const ms = v => (v == null || !Number.isFinite(v) ? '–' : `${(v * 1e3).toFixed(3)} ms`);

async function pollMetrics() {
  if (document.hidden) return;
  await background(async () => {
    const m = parseMetrics(await request('GET', '/metrics', undefined, true));
    const body = $('#metrics tbody');
    for (const r of robots) { // cells updated in place: no new rows, no reflow for equal text
      const x = m[r.id] || { buckets: [] };
      let tr = body.querySelector(`tr[data-robot="${r.id}"]`);
      if (!tr) {
        tr = el('tr', { 'data-robot': r.id });
        tr.append(el('td', {}, r.id), el('td'), el('td', { class: 'missed' }), el('td'), el('td'), el('td'));
        body.append(tr);
      }
      const cells = [String(x.ticks ?? '–'), String(x.missed ?? '–'), String(x.lateOffers ?? '–'),
        ms(x.count ? x.sum / x.count : null), ms(p99Bound(x))];
      cells.forEach((text, i) => setText(tr.children[i + 1], text));
    }
  });
}

// -- for tests and the curious: what the page holds ------------------------------------------------
window.wosplanDashboard = {
  get started() { return started; },
  get sceneReady() { return sceneReady; },
  get sceneDrawn() { // no frame owed: the canvas shows the latest pose
    return !!scene && sceneReady && !scene.dirty && !scene.pending && !rafDue && frameAt === Infinity && dirty.poses.size === 0;
  },
  frames: () => ({ ...frames, scene: scene ? scene.renders : 0 }),
  meshes: () => (scene ? { detailed: scene.detailed, software: scene.software, renderer: scene.rendererName, drawn: scene.drawn || null } : null),
  robots: () => robots.map(r => r.id),
  state: id => state[id] || null,
  status: id => robotStatus[id] || null,
  lastMove: () => lastMove,
  plotData: () => (plots ? plots.data() : null),
  selectRobot, selectJoint: j => { joint = j; $('#joint-select').value = j; drawPlots(); },
  pathPoints: id => (scene ? scene.pathPoints(id) : []),
  stats: () => ({ ...stats, seconds: (performance.now() - stats.since) / 1000 }),
  get stateRate() { return stateRate; }, // as the daemon confirmed it
  get frameHz() { return frameHz(); },
  get sceneHz() { return sceneHz(); },
};

start();
