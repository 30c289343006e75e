// roadtwin digital twin page: the 3D roadway and machines, pose / PLC panels, charts, commands.
// Live data comes pushed over the WebSocket (/ws); history from /api/history; nothing else.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { Chart } from '/static/chart.js';

const $ = (id) => document.getElementById(id);
const DEG = Math.PI / 180;
// frames: animation frames of the page; renders: those that drew the scene (it is drawn only
// when something changed: new data, the camera moved, a resize; three.js "render on demand")
const twin = (window.__twin = { latencies: [], frames: 0, renders: 0, drawn: {}, state: 'connecting', site: null });
let dirty = true;
const nowMs = () => performance.timeOrigin + performance.now();

let site = null;
let session = { user: null, role: null };
let selected = null;
const machines = {}; // id -> {pose, poseRx, plc, group, boom, trail, trailPts, newPose}
let ws = null;
let wsOpen = false;
let backoffMs = 500;

// ------------------------------------------------------------------ frame conversion
// The roadway frame is right-handed, metres: x along the roadway, y to the left, z up (body
// frame: x forward, y left, z up). three.js is right-handed with y up. THE conversion is here
// and only here: every roadway object is a child of `roadwayGroup`, rotated -90 deg about x,
// which maps roadway (x, y, z) to three.js (x, z, -y). A rotation keeps handedness, so nothing
// is mirrored (the paper's Unity twin had to flip an axis: Unity is left-handed).
const roadwayGroup = new THREE.Group();
roadwayGroup.rotation.x = -Math.PI / 2;
function roadwayToThree(p) { return new THREE.Vector3(p[0], p[2], -p[1]); }

// Body rotation R = Rz(heading) * Ry(-pitch) * Rx(roll) (MachinePose): three.js Euler order
// 'ZYX' is exactly Rz * Ry * Rx, applied in the roadway frame of roadwayGroup.
function setPose(obj, heading, pitch, roll) { obj.rotation.set(roll * DEG, -pitch * DEG, heading * DEG, 'ZYX'); }

// ------------------------------------------------------------------ API
async function api(path, body) {
  const init = body === undefined ? {} : {
    method: 'POST', headers: { 'Content-Type': 'application/json', 'X-Roadtwin': '1' },
    body: JSON.stringify(body),
  };
  const r = await fetch(path, { credentials: 'same-origin', ...init });
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  return { ok: r.ok, status: r.status, data };
}

// ------------------------------------------------------------------ scene
const renderer = new THREE.WebGLRenderer({ canvas: $('scene-canvas'), antialias: false, preserveDrawingBuffer: true, powerPreference: 'high-performance' });
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x20262e);
scene.add(roadwayGroup);
const camera = new THREE.PerspectiveCamera(55, 1, 0.05, 500);
const controls = new OrbitControls(camera, renderer.domElement);
controls.addEventListener('change', () => { dirty = true; });
scene.add(new THREE.HemisphereLight(0xdde8ff, 0x30302a, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.4);
sun.position.set(5, 12, 6);
scene.add(sun);

function box(w, d, h, color, opts = {}) {
  return new THREE.Mesh(new THREE.BoxGeometry(w, d, h), new THREE.MeshLambertMaterial({ color, ...opts }));
}

function buildRoadway(s) {
  const r = s.roadway;
  if (r.segments) return buildRoadwaySegments(s); // the site's roadway model ([site.roadway])
  const L = r.x1 - r.x0, W = r.y1 - r.y0, H = r.z1 - r.z0;
  const cx = (r.x0 + r.x1) / 2, cy = (r.y0 + r.y1) / 2;
  const floor = new THREE.Mesh(new THREE.PlaneGeometry(L, W),
    new THREE.MeshLambertMaterial({ color: 0x4a4438, side: THREE.DoubleSide }));
  floor.position.set(cx, cy, r.z0);
  roadwayGroup.add(floor);
  const grid = new THREE.GridHelper(Math.max(L, W), Math.max(1, Math.round(Math.max(L, W))), 0x6d6655, 0x57513f);
  grid.rotation.x = Math.PI / 2; // GridHelper lies in its x-z plane: into the roadway x-y plane
  grid.position.set(cx, cy, r.z0 + 0.002);
  roadwayGroup.add(grid);
  const wallMat = new THREE.MeshLambertMaterial({ color: 0x59616b, transparent: true, opacity: 0.35, side: THREE.DoubleSide, depthWrite: false });
  for (const y of [r.y0, r.y1]) {
    const wall = new THREE.Mesh(new THREE.PlaneGeometry(L, H), wallMat);
    wall.rotation.x = Math.PI / 2; // plane normal +z -> -y: a wall standing on the floor
    wall.position.set(cx, y, r.z0 + H / 2);
    roadwayGroup.add(wall);
  }
  const roof = new THREE.Mesh(new THREE.PlaneGeometry(L, W),
    new THREE.MeshLambertMaterial({ color: 0x6b7077, transparent: true, opacity: 0.12, side: THREE.DoubleSide, depthWrite: false }));
  roof.position.set(cx, cy, r.z1);
  roadwayGroup.add(roof);
  const ax = s.axis;
  const axisGeom = new THREE.BufferGeometry().setFromPoints([
    new THREE.Vector3(...ax.start_m), new THREE.Vector3(...ax.end_m)]);
  const axisLine = new THREE.Line(axisGeom, new THREE.LineDashedMaterial({ color: 0xffd040, dashSize: 0.2, gapSize: 0.1 }));
  axisLine.computeLineDistances();
  axisLine.position.z = 0.01;
  roadwayGroup.add(axisLine);
  for (const a of s.anchors) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.07, 16, 12), new THREE.MeshLambertMaterial({ color: 0x3fa7ff, emissive: 0x0b3a66 }));
    m.position.set(...a.position_m);
    roadwayGroup.add(m);
  }
  // frame axes at the origin (x red, y green, z blue, in the roadway frame)
  const axes = new THREE.AxesHelper(0.6);
  roadwayGroup.add(axes);
  const centre = roadwayToThree([cx, cy, r.z0]);
  camera.position.copy(centre.clone().add(new THREE.Vector3(-0.6 * L - 1, 0.9 * H + 1.5, 0.9 * W + 2)));
  controls.target.copy(centre);
  controls.update();
}

// The roadway model: per axis segment a floor, two walls and a roof, along the segment's
// heading and grade; the centreline as a dashed polyline (issue 20).
function buildRoadwaySegments(s) {
  const r = s.roadway;
  const floorMat = new THREE.MeshLambertMaterial({ color: 0x4a4438, side: THREE.DoubleSide });
  const wallMat = new THREE.MeshLambertMaterial({ color: 0x59616b, transparent: true, opacity: 0.35, side: THREE.DoubleSide, depthWrite: false });
  const roofMat = new THREE.MeshLambertMaterial({ color: 0x6b7077, transparent: true, opacity: 0.12, side: THREE.DoubleSide, depthWrite: false });
  for (const seg of r.segments) {
    const a = new THREE.Vector3(...seg.start_m), b = new THREE.Vector3(...seg.end_m);
    const dx = b.x - a.x, dy = b.y - a.y, dz = b.z - a.z;
    const run = Math.hypot(dx, dy), L = Math.hypot(run, dz), W = seg.width_m, H = seg.height_m;
    const g = new THREE.Group(); // segment frame: x along it, y to its left, z up from the floor
    g.position.set((a.x + b.x) / 2, (a.y + b.y) / 2, (a.z + b.z) / 2);
    g.rotation.set(0, -Math.atan2(dz, run), Math.atan2(dy, dx), 'ZYX');
    const floor = new THREE.Mesh(new THREE.PlaneGeometry(L, W), floorMat);
    g.add(floor);
    for (const y of [-W / 2, W / 2]) {
      const wall = new THREE.Mesh(new THREE.PlaneGeometry(L, H), wallMat);
      wall.rotation.x = Math.PI / 2;
      wall.position.set(0, y, H / 2);
      g.add(wall);
    }
    const roof = new THREE.Mesh(new THREE.PlaneGeometry(L, W), roofMat);
    roof.position.z = H;
    g.add(roof);
    roadwayGroup.add(g);
  }
  const axisGeom = new THREE.BufferGeometry().setFromPoints(r.axis_m.map((p) => new THREE.Vector3(p[0], p[1], p[2] + 0.01)));
  const axisLine = new THREE.Line(axisGeom, new THREE.LineDashedMaterial({ color: 0xffd040, dashSize: 0.2, gapSize: 0.1 }));
  axisLine.computeLineDistances();
  roadwayGroup.add(axisLine);
  for (const an of s.anchors) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.07, 16, 12), new THREE.MeshLambertMaterial({ color: 0x3fa7ff, emissive: 0x0b3a66 }));
    m.position.set(...an.position_m);
    roadwayGroup.add(m);
  }
  roadwayGroup.add(new THREE.AxesHelper(0.6));
  const L = r.x1 - r.x0, W = r.y1 - r.y0, H = r.z1 - r.z0;
  const centre = roadwayToThree([(r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2, r.z0]);
  camera.position.copy(centre.clone().add(new THREE.Vector3(-0.6 * L - 1, 0.9 * H + 1.5, 0.9 * W + 2)));
  controls.target.copy(centre);
  controls.update();
}

function buildMachine(m) {
  const b = m.body;
  const group = new THREE.Group();
  const body = box(b.length_m, b.width_m, b.height_m, 0xd8a21a);
  group.add(body);
  const cab = box(b.length_m * 0.25, b.width_m * 0.35, b.height_m * 0.5, 0x30343a);
  cab.position.set(-b.length_m * 0.25, -b.width_m * 0.25, b.height_m * 0.75);
  group.add(cab);
  for (const p of Object.values(m.tags)) {
    const t = new THREE.Mesh(new THREE.SphereGeometry(0.05, 12, 8), new THREE.MeshLambertMaterial({ color: 0xff4d6d }));
    t.position.set(...p);
    group.add(t);
  }
  // the boom turns about its pivot at the front top of the body: swing about body z
  // (positive left), lift about body -y (positive up), as the PLC reports them
  const boom = new THREE.Group();
  boom.position.set(b.length_m / 2, 0, b.height_m / 2);
  const arm = new THREE.Mesh(new THREE.CylinderGeometry(0.12, 0.15, b.boom_length_m, 16), new THREE.MeshLambertMaterial({ color: 0xb08614 }));
  arm.rotation.z = -Math.PI / 2; // cylinder axis y -> boom axis x
  arm.position.x = b.boom_length_m / 2;
  boom.add(arm);
  const head = new THREE.Mesh(new THREE.CylinderGeometry(b.head_radius_m * 0.8, b.head_radius_m, b.head_length_m, 20),
    new THREE.MeshLambertMaterial({ color: 0x8c9096 }));
  head.rotation.z = -Math.PI / 2;
  head.position.x = b.boom_length_m + b.head_length_m / 2;
  boom.add(head);
  group.add(boom);
  group.visible = false;
  roadwayGroup.add(group);
  const trailGeom = new THREE.BufferGeometry();
  trailGeom.setAttribute('position', new THREE.BufferAttribute(new Float32Array(3 * TRAIL_POINTS), 3));
  trailGeom.setDrawRange(0, 0);
  const trail = new THREE.Line(trailGeom, new THREE.LineBasicMaterial({ color: 0x7cf0ff }));
  roadwayGroup.add(trail);
  return { group, boom, trail, trailPts: [], trailRewrite: true };
}

const TRAIL_POINTS = 4000;
// The trail is appended to its buffer; only the new point is uploaded, except after the
// buffer was compacted (then all of it, until the next render).
function pushTrail(st, x, y, z) {
  const pts = st.trailPts;
  const last = pts[pts.length - 1];
  if (last && Math.hypot(last[0] - x, last[1] - y, last[2] - z) < 0.01) return;
  const attr = st.trail.geometry.attributes.position;
  const arr = attr.array;
  if (pts.length >= TRAIL_POINTS) { // full: keep the newer half
    pts.splice(0, TRAIL_POINTS / 2);
    pts.forEach((p, i) => { arr[3 * i] = p[0]; arr[3 * i + 1] = p[1]; arr[3 * i + 2] = p[2]; });
    st.trailRewrite = true;
  }
  const i = pts.length;
  pts.push([x, y, z]);
  arr[3 * i] = x; arr[3 * i + 1] = y; arr[3 * i + 2] = z;
  if (st.trailRewrite) attr.clearUpdateRanges(); // no range: the whole buffer
  else attr.addUpdateRange(3 * i, 3);
  attr.needsUpdate = true;
  st.trail.geometry.setDrawRange(0, pts.length);
  dirty = true;
}

function resize() {
  const c = renderer.domElement;
  const w = c.clientWidth || 800, h = c.clientHeight || 500;
  if (c.width !== w || c.height !== h) {
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    dirty = true;
  }
}

function frame() {
  requestAnimationFrame(frame);
  resize();
  controls.update();
  twin.frames++;
  if (!dirty) return;
  dirty = false;
  renderer.render(scene, camera);
  twin.renders++;
  for (const st of Object.values(machines)) st.trailRewrite = false;
  const now = nowMs();
  for (const [id, st] of Object.entries(machines)) {
    if (st.newPose) { // drawn now: blink time -> on screen
      twin.latencies.push(now - st.pose.t_ns / 1e6);
      twin.drawn[id] = st.pose.t_ns;
      st.newPose = false;
    }
  }
  if (twin.latencies.length > 20000) twin.latencies.splice(0, 10000);
}

// ------------------------------------------------------------------ panels
const fmt = (v, d = 3) => (v === null || v === undefined || !Number.isFinite(v) ? '–' : v.toFixed(d));
const wrap180 = (a) => ((((a + 180) % 360) + 360) % 360) - 180;

function deviation(p) {
  const a = site.axis.start_m, b = site.axis.end_m;
  const ux0 = b[0] - a[0], uy0 = b[1] - a[1];
  const n = Math.hypot(ux0, uy0) || 1;
  const ux = ux0 / n, uy = uy0 / n;
  const lateral = ux * (p.y_m - a[1]) - uy * (p.x_m - a[0]); // positive: left of the axis
  const headingErr = wrap180(p.heading_deg - Math.atan2(uy, ux) / DEG);
  return { lateral, headingErr };
}

function showPose() {
  const st = machines[selected];
  const p = st && st.pose;
  $('pose-machine').textContent = selected || '';
  if (!p) return;
  const m = site.machines.find((x) => x.id === selected);
  // 1-sigma from MachinePose v2 (the tags' covariances through the rigid fit); a pose without
  // it (v1, a singular fit) shows an estimate marked "~": the fit RMS, and for the angles the
  // RMS over the shortest tag baseline
  const known = (v) => Array.isArray(v) && v.length === 3;
  const rmsAng = Math.atan2(p.fit_rms_m, m.tag_baseline_m) / DEG;
  const sPos = known(p.sigma_m) ? p.sigma_m : [p.fit_rms_m, p.fit_rms_m, p.fit_rms_m];
  const sAng = known(p.sigma_deg) ? p.sigma_deg : [rmsAng, rmsAng, rmsAng];
  const pm = known(p.sigma_m) ? '±' : '±~';
  const pa = known(p.sigma_deg) ? '±' : '±~';
  $('pose-x').textContent = `${fmt(p.x_m)} ${pm} ${fmt(sPos[0])} m`;
  $('pose-y').textContent = `${fmt(p.y_m)} ${pm} ${fmt(sPos[1])} m`;
  $('pose-z').textContent = `${fmt(p.z_m)} ${pm} ${fmt(sPos[2])} m`;
  $('pose-heading').textContent = `${fmt(p.heading_deg, 2)} ${pa} ${fmt(sAng[0], 2)}°`;
  $('pose-pitch').textContent = `${fmt(p.pitch_deg, 2)} ${pa} ${fmt(sAng[1], 2)}°`;
  $('pose-roll').textContent = `${fmt(p.roll_deg, 2)} ${pa} ${fmt(sAng[2], 2)}°`;
  $('pose-fit').textContent = `${fmt(p.fit_rms_m * 100, 1)} cm rms (${p.tags.length} tags)`;
  $('pose-quality').textContent = p.quality;
  $('pose-quality').className = p.quality === 'ok' ? '' : 'warn';
  $('pose-flags').textContent = p.flags.length ? p.flags.join(', ') : 'none';
  // MachinePose v3: what the pose filter used (uwb, floor, inclinometer, odometry, ...); a
  // rigid fit of the tags' fixes names none
  $('pose-inputs').textContent = Array.isArray(p.inputs) && p.inputs.length ? p.inputs.join(', ') : 'tag fixes';
  const d = deviation(p);
  $('pose-lateral').textContent = `${fmt(d.lateral)} m`;
  $('pose-heading-err').textContent = `${fmt(d.headingErr, 2)}°`;
}

function valueText(name, v) {
  if (typeof v === 'boolean') return v ? 'yes' : 'no';
  if (name === 'mode') return `${site.modes[String(v)] ?? v}`;
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toFixed(2);
  return String(v);
}

function alarmsOf(plc) {
  const out = [];
  if (!plc) return out;
  const v = plc.values;
  if (typeof v.methane_pct === 'number' && v.methane_pct > site.methane_limit_pct) out.push(['alarm', `METHANE ${v.methane_pct.toFixed(2)} % (limit ${site.methane_limit_pct} %)`]);
  if (v.emergency_stop === true) out.push(['alarm', 'EMERGENCY STOP']);
  if (typeof v.fault_code === 'number' && v.fault_code !== 0) out.push(['alarm', `FAULT ${v.fault_code}`]);
  if (plc.quality !== 'good') out.push(['warn', `PLC data ${plc.quality}`]);
  return out;
}

function showPlc() {
  const st = machines[selected];
  const plc = st && st.plc;
  const table = $('plc-table');
  const alarms = $('alarms');
  alarms.replaceChildren();
  if (!plc) { table.replaceChildren(); $('plc-quality').textContent = ''; return; }
  $('plc-quality').textContent = plc.quality;
  const bad = new Set(plc.flags.map((f) => f.split(':')[1]));
  const rows = Object.keys(plc.values).sort().map((name) => {
    const tr = document.createElement('tr');
    tr.dataset.name = name;
    if (bad.has(name)) tr.className = 'bad';
    for (const [cls, text] of [['', name], ['val', valueText(name, plc.values[name])], ['unit', site.units[name] || '']]) {
      const td = document.createElement('td');
      td.className = cls;
      td.textContent = text;
      tr.append(td);
    }
    return tr;
  });
  table.replaceChildren(...rows);
  for (const [cls, text] of alarmsOf(plc)) {
    const div = document.createElement('div');
    div.className = cls;
    div.textContent = text;
    alarms.append(div);
  }
}

// ------------------------------------------------------------------ charts
const charts = {};
function makeCharts() {
  const win = site.history_s * 1000;
  charts.pose = new Chart($('chart-pose'), [
    { name: 'x', label: 'x', unit: ' m', color: '#ff7a7a' },
    { name: 'y', label: 'y', unit: ' m', color: '#7aff9a' },
    { name: 'lat', label: 'lateral', unit: ' m', color: '#ffd040' }], win);
  charts.angle = new Chart($('chart-angle'), [
    { name: 'heading', label: 'heading', unit: '°', color: '#7ac8ff' },
    { name: 'pitch', label: 'pitch', unit: '°', color: '#ff9af0' },
    { name: 'roll', label: 'roll', unit: '°', color: '#c0c0c0' }], win);
  charts.plc = new Chart($('chart-plc'), [
    { name: 'cutter_current_a', label: 'cutter', unit: ' A', color: '#ffb060', digits: 0 },
    { name: 'methane_pct', label: 'CH4', unit: ' %', color: '#ff5050' },
    { name: 'boom_swing_deg', label: 'swing', unit: '°', color: '#60d0ff', digits: 1 }], win);
}
function chartPose(p) {
  const t = p.t_ns / 1e6;
  charts.pose.add('x', t, p.x_m); charts.pose.add('y', t, p.y_m);
  charts.pose.add('lat', t, deviation(p).lateral);
  charts.angle.add('heading', t, p.heading_deg); charts.angle.add('pitch', t, p.pitch_deg);
  charts.angle.add('roll', t, p.roll_deg);
}
function chartPlc(t_ns, values) {
  for (const s of charts.plc.series) if (typeof values[s.name] === 'number') charts.plc.add(s.name, t_ns / 1e6, values[s.name]);
}

async function loadHistory(id) {
  const r = await api(`/api/history?machine=${encodeURIComponent(id)}&since_s=${site.history_s}`);
  if (!r.ok || !r.data) return;
  const st = machines[id];
  const cols = r.data.pose_columns;
  const ix = Object.fromEntries(cols.map((c, i) => [c, i]));
  for (const row of r.data.pose) {
    const p = { t_ns: row[ix.t_ns], x_m: row[ix.x_m], y_m: row[ix.y_m], z_m: row[ix.z_m],
      heading_deg: row[ix.heading_deg], pitch_deg: row[ix.pitch_deg], roll_deg: row[ix.roll_deg] };
    pushTrail(st, p.x_m, p.y_m, p.z_m);
    if (id === selected) chartPose(p);
  }
  if (id === selected) for (const [t, values] of r.data.plc) chartPlc(t, values);
}

// ------------------------------------------------------------------ live data
function onPose(msg, rxMs) {
  const st = machines[msg.machine];
  if (!st) return;
  if (st.pose && msg.t_ns < st.pose.t_ns) return; // older than what is shown
  st.pose = msg;
  st.poseRx = rxMs;
  st.newPose = true;
  dirty = true;
  st.group.visible = true;
  st.group.position.set(msg.x_m, msg.y_m, msg.z_m);
  setPose(st.group, msg.heading_deg, msg.pitch_deg, msg.roll_deg);
  pushTrail(st, msg.x_m, msg.y_m, msg.z_m);
  if (msg.machine === selected) { chartPose(msg); showPose(); }
}

// the tags' own fixes (TagFix), small markers where the locator puts them
const tagMarkers = {};
const tagMaterial = new THREE.MeshBasicMaterial({ color: 0x9dff6a });
function onFix(msg) {
  let m = tagMarkers[msg.tag];
  if (!m) {
    m = tagMarkers[msg.tag] = new THREE.Mesh(new THREE.SphereGeometry(0.035, 8, 6), tagMaterial);
    roadwayGroup.add(m);
  }
  m.position.set(msg.x_m, msg.y_m, msg.z_m);
  dirty = true;
}

function onPlc(msg) {
  const st = machines[msg.machine];
  if (!st) return;
  st.plc = msg;
  const v = msg.values;
  if (typeof v.boom_swing_deg === 'number' || typeof v.boom_lift_deg === 'number') {
    st.boom.rotation.set(0, -(v.boom_lift_deg || 0) * DEG, (v.boom_swing_deg || 0) * DEG, 'ZYX');
    dirty = true;
  }
  if (msg.machine === selected) { chartPlc(msg.t_ns, v); showPlc(); }
}

function onResult(msg) {
  const li = document.querySelector(`#cmd-results li[data-command-id="${msg.command_id}"]`);
  if (li) showResult(li, msg);
}

function connect() {
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`;
  ws = new WebSocket(url);
  ws.onopen = () => { wsOpen = true; backoffMs = 500; };
  ws.onmessage = (ev) => {
    const rx = nowMs();
    for (const f of JSON.parse(ev.data)) {
      if (f.kind === 'pose') onPose(f.msg, rx);
      else if (f.kind === 'plc') onPlc(f.msg);
      else if (f.kind === 'fix') onFix(f.msg);
      else if (f.kind === 'cmd_result') onResult(f.msg);
    }
  };
  ws.onclose = () => {
    wsOpen = false;
    setTimeout(connect, backoffMs); // reconnect, backing off up to 5 s
    backoffMs = Math.min(5000, backoffMs * 2);
  };
  ws.onerror = () => {}; // onclose follows and reconnects
}

function machineState(id) {
  if (!wsOpen) return 'disconnected';
  const st = machines[id];
  if (!st || !st.pose || nowMs() - st.poseRx > site.stale_after_s * 1000) return 'stale';
  return 'live';
}

function tick() {
  const state = selected ? machineState(selected) : (wsOpen ? 'stale' : 'disconnected');
  twin.state = state;
  const conn = $('conn');
  conn.dataset.state = state;
  const st = machines[selected];
  const age = st && st.pose ? (nowMs() - st.pose.t_ns / 1e6) / 1000 : null;
  conn.textContent = state === 'live' ? 'live' : state === 'stale'
    ? `STALE: no pose for ${st && st.poseRx ? ((nowMs() - st.poseRx) / 1000).toFixed(1) + ' s' : 'ever'}`
    : 'DISCONNECTED: reconnecting…';
  document.body.classList.toggle('stale', state === 'stale');
  document.body.classList.toggle('disconnected', state === 'disconnected');
  $('pose-age').textContent = age === null ? '–' : `${age.toFixed(1)} s`;
  for (const opt of $('machine-select').options) {
    opt.textContent = `${opt.value} (${machineState(opt.value)})`;
  }
}

// ------------------------------------------------------------------ login and commands
function showSession() {
  const loggedIn = !!session.user;
  $('user-name').textContent = loggedIn ? `${session.user} (${session.role})` : '';
  $('logout').hidden = !loggedIn;
  $('login-form').hidden = loggedIn;
  renderCommands();
}

function showResult(li, r) {
  li.dataset.status = r.status;
  li.textContent = `${li.dataset.label}: ${r.status}${r.check ? ' [' + r.check + ']' : ''} ${r.message}`;
}

async function sendCommand(target, value) {
  const li = document.createElement('li');
  li.dataset.label = `${selected} ${target} = ${value}`;
  li.dataset.status = 'pending';
  li.textContent = `${li.dataset.label}: pending…`;
  $('cmd-results').prepend(li);
  const r = await api('/api/command', { machine: selected, target, value, reason: 'from the twin view' });
  if (r.data && r.data.command_id) li.dataset.commandId = r.data.command_id;
  if (r.ok && r.data.result) showResult(li, r.data.result);
  else { li.dataset.status = 'error'; li.textContent = `${li.dataset.label}: ${(r.data && r.data.error) || 'HTTP ' + r.status}`; }
}

function renderCommands() {
  const box = $('commands');
  box.replaceChildren();
  if (!site) return;
  if (!site.commands_enabled) { box.textContent = 'commands are not configured on this server'; return; }
  if (session.role !== 'operator') { box.textContent = 'log in as an operator to command'; return; }
  const m = site.machines.find((x) => x.id === selected);
  for (const t of m.targets) {
    const row = document.createElement('div');
    row.className = 'cmd';
    const btn = document.createElement('button');
    btn.type = 'button';
    btn.dataset.target = t.name;
    btn.textContent = t.name.replaceAll('_', ' ');
    if (t.type === 'bool') {
      btn.onclick = () => sendCommand(t.name, t.values[0]);
      row.append(btn);
    } else {
      const inp = document.createElement('input');
      inp.type = 'number'; inp.min = t.min; inp.max = t.max;
      inp.step = t.type === 'int' ? 1 : (t.max - t.min) / 100;
      inp.value = t.min; inp.dataset.target = t.name;
      const unit = document.createElement('span');
      unit.textContent = `${t.unit} [${t.min}…${t.max}]`;
      btn.onclick = () => sendCommand(t.name, t.type === 'int' ? parseInt(inp.value, 10) : parseFloat(inp.value));
      row.append(btn, inp, unit);
    }
    box.append(row);
  }
}

$('login-form').addEventListener('submit', async (ev) => {
  ev.preventDefault();
  const r = await api('/api/login', { user: $('login-user').value, password: $('login-password').value });
  $('login-password').value = '';
  if (!r.ok) { $('login-status').textContent = (r.data && r.data.error) || `HTTP ${r.status}`; return; }
  $('login-status').textContent = '';
  session = r.data;
  showSession();
  if (!site) start();
});
$('logout').addEventListener('click', async () => {
  await api('/api/logout', {});
  session = { user: null, role: null };
  showSession();
  if (twin.viewing === 'login') location.reload();
});

// ------------------------------------------------------------------ start
async function start() {
  const r = await api('/api/site');
  if (!r.ok) { $('login-form').hidden = false; return; }
  site = twin.site = r.data;
  $('main').hidden = false;
  $('site-name').textContent = `site ${site.site}`;
  buildRoadway(site);
  const sel = $('machine-select');
  for (const m of site.machines) {
    machines[m.id] = { pose: null, poseRx: 0, plc: null, newPose: false, ...buildMachine(m) };
    const opt = document.createElement('option');
    opt.value = m.id; opt.textContent = m.id;
    sel.append(opt);
  }
  selected = site.machines.length ? site.machines[0].id : null;
  sel.onchange = () => {
    selected = sel.value;
    for (const c of Object.values(charts)) c.clear();
    showPose(); showPlc(); renderCommands();
    loadHistory(selected);
  };
  makeCharts();
  renderCommands();
  connect();
  requestAnimationFrame(frame);
  setInterval(tick, 250);
  setInterval(() => { const t = nowMs(); for (const c of Object.values(charts)) c.draw(t); }, 500);
  for (const m of site.machines) loadHistory(m.id);
}

(async () => {
  const s = await api('/api/session');
  session = s.data || session;
  twin.viewing = session.viewing;
  showSession();
  if (session.viewing === 'open' || session.user) start();
  else $('conn').textContent = 'log in to view';
})();
