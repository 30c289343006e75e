// roadtwin digital twin page: the 3D roadway and machines, guidance, alarms, pose / PLC panels,
// charts, commands. Live data comes pushed over the WebSocket (/ws); history from /api/history.
// Report by exception (docs/dashboard.md, ISA-101): grey when normal; red = high-priority
// alarm, amber = medium alarm or out of tolerance, magenta = low-priority alarm; stale or
// invalid data greyed and hatched with its age.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { Charts } from '/static/chart.js';

const $ = (id) => document.getElementById(id);
const DEG = Math.PI / 180;
// frames: animation frames of the page; renders: those that drew the scene (it is drawn only
// when something changed: new data, the camera moved, a resize; three.js "render on demand")
const twin = (window.__twin = { latencies: [], frames: 0, renders: 0, drawn: {}, state: 'connecting', site: null, view: 'chase', plcState: {} });
let dirty = true;
const nowMs = () => performance.timeOrigin + performance.now();

let site = null;
let session = { user: null, role: null };
let selected = null;
// id -> {pose, poseLag, poseRx, guidance, plc, plcLag, plcRx, linkUp, group, ...}
const machines = {};
let ws = null;
let wsOpen = false;
let backoffMs = 500;
let alarmSnap = { summary: [], shelved: [], events: [] };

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

// ------------------------------------------------------------------ freshness
// The age of a value is taken from the data's own time: the server stamps each frame with its
// receive time rx_ns, so age = (rx_ns - t_ns) [the pipeline's lag, server clock against the
// data's clock] + the time since the frame arrived here [browser clock only]: no comparison of
// the browser's clock with the server's.
function ageS(lagMs, rxLocal) { return rxLocal ? (lagMs + (nowMs() - rxLocal)) / 1000 : null; }
function poseAge(st) { return st && st.pose ? ageS(st.poseLag, st.poseRx) : null; }
function plcAge(st) { return st && st.plc ? ageS(st.plcLag, st.plcRx) : null; }
// 'live' only for fresh data: a pose younger than [dashboard] stale_after_s
function machineState(id) {
  if (!wsOpen) return 'disconnected';
  const a = poseAge(machines[id]);
  if (a === null || a > site.stale_after_s) return 'stale';
  return 'live';
}
// the PLC values of a machine: 'none' (no PLC data ever), 'good', 'stale' (older than
// plc_stale_after_s), 'lost' (plc-collector says the link is down) or 'bad' (OPC UA quality)
function plcState(id) {
  const st = machines[id];
  if (!st || !st.plc) return 'none';
  if (!wsOpen) return 'stale';
  if (st.linkUp === false) return 'lost';
  const a = plcAge(st);
  if (a > site.plc_stale_after_s) return 'stale';
  if (st.plc.quality === 'bad') return 'bad';
  return 'good';
}
const fmtAge = (a) => (a === null ? '–' : a < 100 ? `${a.toFixed(1)} s` : `${Math.round(a)} s`);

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
scene.background = new THREE.Color(0x2a2e33);
scene.add(roadwayGroup);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 2000);
const controls = new OrbitControls(camera, renderer.domElement);
controls.maxPolarAngle = Math.PI / 2 - 0.03; // never below the target's horizon: the floor
controls.enabled = false;
controls.addEventListener('change', () => { dirty = true; keepAboveFloor(); });
scene.add(new THREE.HemisphereLight(0xdde8ff, 0x30302a, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.4);
sun.position.set(5, 12, 6);
scene.add(sun);
let floorY = 0; // three.js y of the lowest floor point (the camera stays above it)
const siteView = { c: [0, 0, 0], span: 10 }; // the roadway's centre and extent (the site preset)

function box(w, d, h, color, opts = {}) {
  return new THREE.Mesh(new THREE.BoxGeometry(w, d, h), new THREE.MeshLambertMaterial({ color, ...opts }));
}

// a ribbon along the axis polyline: offsets (e, v) of its two edges, per axis point
function ribbon(axis, edgeA, edgeB, material) {
  const pos = [];
  const idx = [];
  const n = axis.length;
  for (let i = 0; i < n; i++) {
    const a = axis[Math.max(0, i - 1)], b = axis[Math.min(n - 1, i + 1)];
    const dx = b[0] - a[0], dy = b[1] - a[1], L = Math.hypot(dx, dy) || 1;
    const left = [-dy / L, dx / L];
    for (const [e, v] of [edgeA, edgeB]) pos.push(axis[i][0] + e * left[0], axis[i][1] + e * left[1], axis[i][2] + v);
    if (i > 0) { const k = 2 * i; idx.push(k - 2, k - 1, k, k - 1, k + 1, k); }
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.Float32BufferAttribute(pos, 3));
  g.setIndex(idx);
  g.computeVertexNormals();
  return new THREE.Mesh(g, material);
}

// The roadway drawn from the roadway model (/api/site roadway_model: the floor centreline
// polyline, width, height): floor, walls, a faint roof, the dashed design axis and chainage
// ticks every 10 m (1 m on a short roadway). Nothing beyond the walls.
function buildRoadway(s) {
  const rm = s.roadway_model;
  const axis = rm.axis_m, W = rm.width_m, H = rm.height_m;
  const side = THREE.DoubleSide;
  roadwayGroup.add(ribbon(axis, [-W / 2, 0], [W / 2, 0], new THREE.MeshLambertMaterial({ color: 0x5a554b, side })));
  const wallMat = new THREE.MeshLambertMaterial({ color: 0x6a7078, transparent: true, opacity: 0.35, side, depthWrite: false });
  roadwayGroup.add(ribbon(axis, [W / 2, 0], [W / 2, H], wallMat));
  roadwayGroup.add(ribbon(axis, [-W / 2, 0], [-W / 2, H], wallMat));
  roadwayGroup.add(ribbon(axis, [-W / 2, H], [W / 2, H], new THREE.MeshLambertMaterial({ color: 0x70757c, transparent: true, opacity: 0.08, side, depthWrite: false })));
  const axisLine = new THREE.Line(new THREE.BufferGeometry().setFromPoints(axis.map((p) => new THREE.Vector3(p[0], p[1], p[2] + 0.01))),
    new THREE.LineDashedMaterial({ color: 0xb8b8b0, dashSize: 0.3, gapSize: 0.2 }));
  axisLine.computeLineDistances();
  roadwayGroup.add(axisLine);
  // chainage ticks across the floor
  const cum = [0];
  for (let i = 1; i < axis.length; i++) cum.push(cum[i - 1] + Math.hypot(axis[i][0] - axis[i - 1][0], axis[i][1] - axis[i - 1][1]));
  const total = cum[cum.length - 1];
  const step = total > 30 ? 10 : 1;
  const tick = [];
  for (let c = 0; c <= total + 1e-6; c += step) {
    let k = 0;
    while (k < axis.length - 2 && cum[k + 1] < c) k++;
    const a = axis[k], b = axis[k + 1], L = cum[k + 1] - cum[k], u = (c - cum[k]) / L;
    const dx = (b[0] - a[0]) / L, dy = (b[1] - a[1]) / L;
    const x = a[0] + u * (b[0] - a[0]), y = a[1] + u * (b[1] - a[1]), z = a[2] + u * (b[2] - a[2]) + 0.012;
    const half = (c % (step * 5) === 0 ? 0.5 : 0.25) * W;
    tick.push(new THREE.Vector3(x + dy * half, y - dx * half, z), new THREE.Vector3(x - dy * half, y + dx * half, z));
  }
  roadwayGroup.add(new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(tick), new THREE.LineBasicMaterial({ color: 0x8a8578 })));
  for (const a of s.anchors) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.07, 16, 12), new THREE.MeshLambertMaterial({ color: 0x9aa6b2 }));
    m.position.set(...a.position_m);
    roadwayGroup.add(m);
  }
  floorY = Math.min(...axis.map((p) => p[2]));
  const lo = [0, 1, 2].map((i) => Math.min(...axis.map((p) => p[i]))), hi = [0, 1, 2].map((i) => Math.max(...axis.map((p) => p[i])));
  siteView.c = [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2);
  siteView.span = Math.max(hi[0] - lo[0], hi[1] - lo[1], W * 3);
  const mid = axis[Math.floor(axis.length / 2)];
  const centre = roadwayToThree(mid);
  camera.position.copy(centre.clone().add(new THREE.Vector3(-0.4 * total - 2, 0.5 * H + 3, W + 3)));
  controls.target.copy(centre);
  controls.update();
}

const BODY = 0x9c9a94, BOOM = 0x84827c, HIGHLIGHT = 0xffffff;
function buildMachine(m) {
  const b = m.body;
  const group = new THREE.Group();
  const mats = [];
  const mat = (color) => { const x = new THREE.MeshLambertMaterial({ color, transparent: true, opacity: 1 }); mats.push(x); return x; };
  group.add(new THREE.Mesh(new THREE.BoxGeometry(b.length_m, b.width_m, b.height_m), mat(BODY)));
  const cab = new THREE.Mesh(new THREE.BoxGeometry(b.length_m * 0.25, b.width_m * 0.35, b.height_m * 0.5), mat(0x3a3e44));
  cab.position.set(-b.length_m * 0.25, -b.width_m * 0.25, b.height_m * 0.75);
  group.add(cab);
  for (const p of Object.values(m.tags)) {
    const t = new THREE.Mesh(new THREE.SphereGeometry(0.05, 12, 8), mat(0xc8c8c8));
    t.position.set(...p);
    group.add(t);
  }
  // the boom turns about its pivot at the front top of the body: swing about body z
  // (positive left), lift about body -y (positive up), as the PLC reports them
  const boom = new THREE.Group();
  boom.position.set(b.length_m / 2, 0, b.height_m / 2);
  const arm = new THREE.Mesh(new THREE.CylinderGeometry(0.12, 0.15, b.boom_length_m, 16), mat(BOOM));
  arm.rotation.z = -Math.PI / 2; // cylinder axis y -> boom axis x
  arm.position.x = b.boom_length_m / 2;
  boom.add(arm);
  const head = new THREE.Mesh(new THREE.CylinderGeometry(b.head_radius_m * 0.8, b.head_radius_m, b.head_length_m, 20), mat(0x70747a));
  head.rotation.z = -Math.PI / 2;
  head.position.x = b.boom_length_m + b.head_length_m / 2;
  boom.add(head);
  group.add(boom);
  // the selection: white edges around the body and a ring on the floor
  const edges = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(b.length_m * 1.06, b.width_m * 1.1, b.height_m * 1.08)),
    new THREE.LineBasicMaterial({ color: HIGHLIGHT }));
  group.add(edges);
  const ring = new THREE.Mesh(new THREE.RingGeometry(Math.max(b.length_m, b.width_m) * 0.75, Math.max(b.length_m, b.width_m) * 0.82, 48),
    new THREE.MeshBasicMaterial({ color: HIGHLIGHT, side: THREE.DoubleSide, transparent: true, opacity: 0.7 }));
  ring.position.z = -b.height_m / 2 + 0.02;
  group.add(ring);
  group.visible = false;
  roadwayGroup.add(group);
  const trailGeom = new THREE.BufferGeometry();
  trailGeom.setAttribute('position', new THREE.BufferAttribute(new Float32Array(3 * TRAIL_POINTS), 3));
  trailGeom.setDrawRange(0, 0);
  const trail = new THREE.Line(trailGeom, new THREE.LineBasicMaterial({ color: 0x9fb4c8 }));
  roadwayGroup.add(trail);
  return { group, boom, trail, mats, edges, ring, body: b, trailPts: [], trailRewrite: true, ghost: null };
}

// stale pose: the model ghosted (transparent, no depth write); fresh: solid
function setGhost(st, ghost) {
  if (st.ghost === ghost) return;
  st.ghost = ghost;
  for (const m of st.mats) { m.opacity = ghost ? 0.25 : 1; m.depthWrite = !ghost; m.needsUpdate = true; }
  dirty = true;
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

// ------------------------------------------------------------------ camera presets
// chase: behind and above along the heading; plan: from above, heading up; side: from the
// left (pitch reads as the body's slope); rear: from behind, low (roll reads as its tilt);
// free: orbit about the machine, never below the floor.
function keepAboveFloor() {
  const minY = floorY + 0.3;
  if (camera.position.y < minY) camera.position.y = minY;
}
function shownPose(st) { return st.scrubPose || st.pose; }
function followCamera() {
  const st = machines[selected];
  const p = st && shownPose(st);
  const view = twin.view;
  if (!p && view !== 'site') return;
  const b = st.body;
  // far enough to see the body and its boom's reach, near enough to read its attitude
  const d = Math.max(3, 1.6 * (b.length_m + b.boom_length_m + b.head_length_m), 2.5 * b.width_m);
  const h = p.heading_deg * DEG;
  const fwd = [Math.cos(h), Math.sin(h)], left = [-Math.sin(h), Math.cos(h)];
  const at = [p.x_m, p.y_m, p.z_m];
  const target = roadwayToThree(at);
  if (view === 'site') { // the whole roadway and every machine (level 1), from above its side
    const eye = [siteView.c[0] - 0.18 * siteView.span, siteView.c[1] - 0.55 * siteView.span, siteView.c[2] + 0.32 * siteView.span];
    const pos = roadwayToThree(eye), tgt = roadwayToThree(siteView.c);
    if (!camera.position.equals(pos)) { camera.position.copy(pos); camera.up.set(0, 1, 0); controls.target.copy(tgt); camera.lookAt(tgt); dirty = true; }
    return;
  }
  if (view === 'free') {
    if (!controls.target.equals(target)) { camera.position.add(target.clone().sub(controls.target)); controls.target.copy(target); dirty = true; }
    return;
  }
  let eye;
  if (view === 'chase') eye = [at[0] - d * fwd[0], at[1] - d * fwd[1], at[2] + 0.55 * d];
  else if (view === 'plan') eye = [at[0] - 0.01 * fwd[0], at[1] - 0.01 * fwd[1], at[2] + 1.15 * d];
  else if (view === 'side') eye = [at[0] + d * left[0], at[1] + d * left[1], at[2] + 0.4];
  else eye = [at[0] - d * fwd[0], at[1] - d * fwd[1], at[2] + 0.6];
  const pos = roadwayToThree(eye);
  if (view === 'plan') camera.up.copy(roadwayToThree([fwd[0], fwd[1], 0]));
  else camera.up.set(0, 1, 0);
  if (!camera.position.equals(pos) || !controls.target.equals(target)) {
    camera.position.copy(pos);
    keepAboveFloor();
    controls.target.copy(target);
    camera.lookAt(target);
    dirty = true;
  }
}
function setView(view) {
  twin.view = view;
  controls.enabled = view === 'free';
  camera.up.set(0, 1, 0);
  for (const b of document.querySelectorAll('#view-tools button')) b.classList.toggle('on', b.dataset.view === view);
  dirty = true;
}
for (const b of document.querySelectorAll('#view-tools button')) b.onclick = () => setView(b.dataset.view);

// the selected machine's size on screen (px): its body's projected bounding box
function screenSize(id) {
  const st = machines[id];
  if (!st || !st.group.visible) return null;
  const bb = new THREE.Box3().setFromObject(st.group.children[0]);
  const c = renderer.domElement;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (let i = 0; i < 8; i++) {
    const v = new THREE.Vector3(i & 1 ? bb.max.x : bb.min.x, i & 2 ? bb.max.y : bb.min.y, i & 4 ? bb.max.z : bb.min.z).project(camera);
    const sx = (v.x + 1) / 2 * c.clientWidth, sy = (1 - v.y) / 2 * c.clientHeight;
    x0 = Math.min(x0, sx); x1 = Math.max(x1, sx); y0 = Math.min(y0, sy); y1 = Math.max(y1, sy);
  }
  return { w: x1 - x0, h: y1 - y0, cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, vw: c.clientWidth, vh: c.clientHeight };
}
twin.screenSize = screenSize;
twin.camera = () => ({ y: camera.position.y, floorY, view: twin.view });
twin.ghosted = () => Object.fromEntries(Object.entries(machines).map(([id, m]) => [id, !!m.ghost]));

function frame() {
  requestAnimationFrame(frame);
  resize();
  followCamera();
  if (twin.view === 'free') controls.update();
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
const signed = (v, d) => (v === null || v === undefined || !Number.isFinite(v) ? '–' : (v >= 0 ? '+' : '') + v.toFixed(d));

function showPose() {
  const st = machines[selected];
  const p = st && st.pose;
  $('pose-machine').textContent = selected || '';
  $('guidance-machine').textContent = selected || '';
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
  const g = st.guidance;
  $('pose-lateral').textContent = g ? `${fmt(g.transverse_m)} m` : '–';
  $('pose-heading-err').textContent = g ? `${fmt(g.heading_err_deg, 2)}°` : '–';
  // the inclinometer against the UWB pitch and roll: a disagreement is marked, not hidden
  const v = st.plc && st.plc.values;
  const incl = $('pose-incl');
  if (v && typeof v.inclinometer_pitch_deg === 'number') {
    const dp = p.pitch_deg - v.inclinometer_pitch_deg, dr = p.roll_deg - v.inclinometer_roll_deg;
    const tol = site.guidance.tolerance_pitch_deg;
    const off = Math.abs(dp) > tol || Math.abs(dr) > tol;
    incl.textContent = `pitch ${fmt(v.inclinometer_pitch_deg, 2)}°, roll ${fmt(v.inclinometer_roll_deg, 2)}°` +
      (off ? ` (UWB differs by ${signed(dp, 1)}° / ${signed(dr, 1)}°)` : '');
    incl.className = off ? 'out' : '';
  } else { incl.textContent = '–'; incl.className = ''; }
  showGuidance();
}

// a value against its tolerance: bar filled to |v| / (3 tol), the tolerance at a third
function bar(tr, v, tol) {
  const i = tr.querySelector('.bar i');
  if (!i) return;
  const f = Math.max(-1, Math.min(1, v / (3 * tol)));
  i.style.left = `${50 + Math.min(0, f) * 50}%`;
  i.style.width = `${Math.abs(f) * 50}%`;
}

function showGuidance() {
  const st = machines[selected];
  const g = st && st.guidance;
  const table = $('guidance-table');
  if (!g) return;
  const rows = {
    transverse: [`${signed(g.transverse_m, 3)} m ${g.transverse_m >= 0 ? 'L' : 'R'}`, g.transverse_m, g.transverse_tol_m, g.transverse_out, `±${g.transverse_tol_m} m`],
    vertical: [`${signed(g.vertical_m, 3)} m`, g.vertical_m, g.vertical_tol_m, g.vertical_out, `±${g.vertical_tol_m} m`],
    heading: [`${signed(g.heading_err_deg, 2)}°`, g.heading_err_deg, g.heading_tol_deg, g.heading_out, `±${g.heading_tol_deg}°`],
    pitch: [`${signed(g.pitch_err_deg, 2)}°`, g.pitch_err_deg, g.pitch_tol_deg, g.pitch_out, `±${g.pitch_tol_deg}°`],
  };
  $('g-chainage').textContent = `${fmt(g.chainage_m, 2)} m`;
  $('g-length').textContent = `of ${fmt(g.length_m, 1)} m`;
  for (const [k, [text, v, tol, out, tolText]] of Object.entries(rows)) {
    const tr = table.querySelector(`tr[data-g="${k}"]`);
    $(`g-${k}`).textContent = text;
    tr.classList.toggle('out', !!out);
    tr.title = `tolerance ${tolText}`;
    bar(tr, v, tol);
  }
  $('g-face').textContent = g.face_distance_m === null ? 'not defined' : `${fmt(g.face_distance_m, 2)} m`;
  drawPlanStrip(g);
  drawBullseye(g);
}

// plan strip: the roadway 20 m around the machine, chainage across, transverse up (left up)
function drawPlanStrip(g) {
  const c = $('plan-strip'), x = c.getContext('2d');
  const w = c.width, h = c.height;
  const W = site.roadway_model.width_m, span = 20;
  const sx = (s) => ((s - g.chainage_m) / span + 0.5) * w;
  const sy = (e) => h / 2 - (e / (W * 0.6)) * (h / 2);
  x.fillStyle = '#2c3036'; x.fillRect(0, 0, w, h);
  x.fillStyle = '#3b3f45'; x.fillRect(0, sy(W / 2), w, sy(-W / 2) - sy(W / 2));
  const tol = g.transverse_tol_m;
  x.fillStyle = '#4a4f56'; x.fillRect(0, sy(tol), w, sy(-tol) - sy(tol));
  x.strokeStyle = '#9a9a92'; x.setLineDash([5, 4]); x.beginPath(); x.moveTo(0, sy(0)); x.lineTo(w, sy(0)); x.stroke(); x.setLineDash([]);
  x.fillStyle = '#8a8f96'; x.font = '10px system-ui';
  for (let s = Math.ceil((g.chainage_m - span / 2) / 5) * 5; s < g.chainage_m + span / 2; s += 5) { x.fillRect(sx(s), sy(-W / 2), 1, 4); x.fillText(`${s}`, sx(s) + 2, h - 2); }
  if (g.face_distance_m !== null) { x.fillStyle = '#c8c8c0'; x.fillRect(sx(g.chainage_m + g.face_distance_m), sy(W / 2), 3, sy(-W / 2) - sy(W / 2)); }
  const m = site.machines.find((q) => q.id === selected).body;
  x.save();
  x.translate(sx(g.chainage_m), sy(g.transverse_m));
  x.rotate(-g.heading_err_deg * DEG * 1); // screen y is down: a left turn turns up
  x.fillStyle = g.transverse_out || g.heading_out ? '#e0a000' : '#d0d0d0';
  x.fillRect(-m.length_m / 2 / span * w, -m.width_m / 2 / (W * 0.6) * (h / 2), m.length_m / span * w, m.width_m / (W * 0.6) * (h / 2));
  x.restore();
}

// bullseye: transverse across, vertical up, the tolerance box drawn
function drawBullseye(g) {
  const c = $('bullseye'), x = c.getContext('2d');
  const w = c.width, h = c.height;
  const sc = (w / 2) / (3 * Math.max(g.transverse_tol_m, g.vertical_tol_m));
  x.fillStyle = '#2c3036'; x.fillRect(0, 0, w, h);
  x.strokeStyle = '#7d828a';
  x.strokeRect(w / 2 - g.transverse_tol_m * sc, h / 2 - g.vertical_tol_m * sc, 2 * g.transverse_tol_m * sc, 2 * g.vertical_tol_m * sc);
  x.beginPath(); x.moveTo(w / 2, 0); x.lineTo(w / 2, h); x.moveTo(0, h / 2); x.lineTo(w, h / 2); x.stroke();
  const px = Math.max(3, Math.min(w - 3, w / 2 - g.transverse_m * sc)), py = Math.max(3, Math.min(h - 3, h / 2 - g.vertical_m * sc));
  x.fillStyle = g.transverse_out || g.vertical_out ? '#e0a000' : '#e8e8e8';
  x.beginPath(); x.arc(px, py, 4, 0, 2 * Math.PI); x.fill();
}

function valueText(name, v) {
  if (typeof v === 'boolean') return v ? 'yes' : 'no';
  if (name === 'mode') return `${site.modes[String(v)] ?? v}`;
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toFixed(2);
  return String(v);
}

const PLC_STATUS = {
  lost: 'PLC COMMUNICATION LOST: values unknown (last known shown greyed)',
  stale: 'PLC DATA STALE',
  bad: 'PLC data quality bad',
};
// the PLC panel (ISA-101 level 3): grouped by subsystem with human labels, units and the
// limit beside the value; set-points and requests apart from the measurements; greyed and
// hatched with their age when the link is lost or the data are stale
function showPlc() {
  const st = machines[selected];
  const plc = st && st.plc;
  const box = $('plc-table');
  const state = plcState(selected);
  $('plc-panel').dataset.state = state;
  $('plc-quality').textContent = !plc ? '' : state === 'good' || state === 'bad' ? `quality ${plc.quality}` : state.toUpperCase();
  const age = plcAge(st);
  $('plc-age').textContent = plc ? `age ${fmtAge(age)}${st.plcLag > site.plc_stale_after_s * 1000 ? ` (lag ${fmtAge(st.plcLag / 1000)})` : ''}` : '';
  $('plc-status').textContent = PLC_STATUS[state] ? `${PLC_STATUS[state]}, ${fmtAge(age)} old` : '';
  if (!plc) { box.replaceChildren(); return; }
  const bad = new Set(plc.flags.map((f) => f.split(':')[1]));
  const invalid = state === 'lost' || state === 'stale';
  const groups = [];
  const titles = { cutting: 'cutting', travel: 'travel', hydraulics: 'hydraulics', environment: 'environment', state: 'machine state', commands: 'requests' };
  for (const group of site.groups) {
    const shown = (v) => v.name in plc.values || bad.has(v.name); // a bad value may come without one
    const vars = site.variables.filter((v) => v.group === group && !v.writable && shown(v));
    if (group === 'commands') vars.push(...site.variables.filter((v) => v.writable && shown(v)));
    if (!vars.length) continue;
    const t = document.createElement('table');
    t.className = 'plc-group';
    t.dataset.group = group;
    const cap = document.createElement('caption');
    cap.textContent = group === 'commands' ? 'set-points and requests' : titles[group];
    t.append(cap);
    for (const v of vars) {
      const x = plc.values[v.name];
      const tr = document.createElement('tr');
      tr.dataset.name = v.name;
      tr.title = `${v.name}: ${v.description}`;
      const over = typeof x === 'number' && v.limit_high !== null && x > v.limit_high;
      const alarm = over || (v.name === 'emergency_stop' && x === true) || (v.name === 'fault_code' && x !== 0);
      if (bad.has(v.name)) tr.className = 'bad';
      else if (invalid) tr.className = 'invalid';
      else if (alarm) tr.className = 'alarm';
      const limit = v.limit_high !== null ? `≤ ${v.limit_high}` : '';
      const text = bad.has(v.name) && (x === null || x === undefined) ? 'bad' : valueText(v.name, x);
      for (const [cls, text_] of [['label', v.label], ['val', text], ['unit', v.unit || ''], ['limit', limit]]) {
        const td = document.createElement('td');
        td.className = cls;
        td.textContent = text_;
        tr.append(td);
      }
      t.append(tr);
    }
    groups.push(t);
  }
  box.replaceChildren(...groups);
}

// ------------------------------------------------------------------ alarms
const PRIO_RANK = { high: 0, medium: 1, low: 2 };
const hms = (ns) => (ns ? new Date(ns / 1e6).toISOString().substring(11, 19) : '');
function showAlarms() {
  const tbody = $('alarm-table').querySelector('tbody');
  const op = session.role === 'operator';
  const rows = alarmSnap.summary.map((a) => {
    const tr = document.createElement('tr');
    tr.dataset.alarm = `${a.machine}:${a.alarm}`;
    tr.dataset.priority = a.priority;
    tr.dataset.state = a.state;
    tr.title = `${a.title}. Response: ${a.response}`;
    const cells = [['prio', a.priority], ['time', hms(a.raised_ns)], ['machine', a.machine],
      ['msg', `${a.title}: ${a.message}`], ['state', a.state.replace('_', ' ')]];
    for (const [cls, text] of cells) { const td = document.createElement('td'); td.className = cls; td.textContent = text; tr.append(td); }
    const td = document.createElement('td');
    if (op) {
      if (!a.acked) td.append(alarmButton('ack', a, 'ack'));
      td.append(alarmButton('shelve', a, 'shelve'));
    }
    tr.append(td);
    return tr;
  });
  for (const a of alarmSnap.shelved) {
    const tr = document.createElement('tr');
    tr.dataset.alarm = `${a.machine}:${a.alarm}`;
    tr.dataset.state = 'shelved';
    tr.className = 'shelved';
    tr.innerHTML = '<td class="prio"></td><td class="time"></td><td class="machine"></td><td class="msg"></td><td class="state"></td><td></td>';
    tr.children[0].textContent = a.priority; tr.children[1].textContent = hms(a.raised_ns); tr.children[2].textContent = a.machine;
    tr.children[3].textContent = `${a.title} (shelved by ${a.shelved_by} until ${hms(a.shelved_until_ns)}: ${a.shelve_reason})`;
    tr.children[4].textContent = 'shelved';
    if (op) tr.children[5].append(alarmButton('unshelve', a, 'unshelve'));
    rows.push(tr);
  }
  tbody.replaceChildren(...rows);
  const unacked = alarmSnap.summary.filter((a) => !a.acked);
  const top = alarmSnap.summary.reduce((p, a) => Math.min(p, PRIO_RANK[a.priority]), 9);
  $('alarm-count').textContent = `${alarmSnap.summary.length} active/unacked, ${unacked.length} to acknowledge`;
  const pill = $('alarm-pill');
  pill.dataset.state = top === 9 ? 'none' : Object.keys(PRIO_RANK)[top];
  pill.textContent = alarmSnap.summary.length ? `ALARMS ${alarmSnap.summary.length} (${unacked.length} unacked)` : 'no alarms';
  // the overlay on the 3D view: the unacknowledged high-priority ones of every machine
  const overlay = $('alarms');
  overlay.replaceChildren(...alarmSnap.summary.filter((a) => a.priority === 'high' && a.active).map((a) => {
    const div = document.createElement('div');
    div.className = `alarm${a.acked ? ' acked' : ''}`;
    div.textContent = `${a.machine} ${a.title.toUpperCase()}: ${a.message}`;
    return div;
  }));
  $('alarm-log').replaceChildren(...alarmSnap.events.slice(0, 100).map((e) => {
    const li = document.createElement('li');
    li.dataset.event = e.event;
    li.textContent = `${hms(e.t_ns)} ${e.machine} ${e.alarm} ${e.event} [${e.priority}] ${e.message}${e.operator ? ' by ' + e.operator : ''}${e.reason ? ' (' + e.reason + ')' : ''}`;
    return li;
  }));
}
function alarmButton(label, a, action) {
  const b = document.createElement('button');
  b.type = 'button';
  b.textContent = label;
  b.dataset.action = action;
  b.onclick = async () => {
    let reason = '', shelve_s = 0;
    if (action === 'shelve') {
      const tr = b.closest('tr');
      if (!tr.nextSibling || !tr.nextSibling.classList || !tr.nextSibling.classList.contains('shelve-form')) {
        const f = document.createElement('tr');
        f.className = 'shelve-form';
        f.innerHTML = '<td colspan="6">reason <input class="shelve-reason" maxlength="200"> for <select class="shelve-min"><option>10</option><option>30</option><option>60</option></select> min <button type="button" class="shelve-ok">shelve</button></td>';
        f.querySelector('.shelve-ok').onclick = async () => {
          reason = f.querySelector('.shelve-reason').value.trim();
          if (!reason) { $('alarm-feedback').textContent = 'a shelve needs a reason'; return; }
          shelve_s = 60 * parseInt(f.querySelector('.shelve-min').value, 10);
          await alarmAct(a, 'shelve', reason, shelve_s);
        };
        tr.after(f);
      }
      return;
    }
    await alarmAct(a, action, reason, shelve_s);
  };
  return b;
}
async function alarmAct(a, action, reason, shelve_s) {
  const fb = $('alarm-feedback');
  fb.dataset.status = 'pending';
  fb.textContent = `${a.machine} ${a.alarm}: ${action} pending…`;
  const r = await api('/api/alarm', { machine: a.machine, alarm: a.alarm, action, reason, shelve_s });
  fb.dataset.status = r.ok ? 'executed' : 'rejected';
  fb.textContent = `${a.machine} ${a.alarm}: ${action} ${r.ok ? 'done' : 'refused: ' + ((r.data && r.data.error) || r.status)}`;
}

// ------------------------------------------------------------------ charts
let charts = null;
const CHART_WINDOW_S = 120; // the charts show the last two minutes (history_s at most)
const GAP = { pose: 2.0, plc: 2.0 }; // a jump in time longer than this many seconds is a gap
function chartPose(p, g) {
  if (!charts || !g) return;
  const t = p.t_ns / 1e9;
  charts.add('offsets', t, [g.transverse_m, g.vertical_m]);
  charts.add('angles', t, [g.heading_err_deg, g.pitch_err_deg, p.roll_deg]);
}
function chartPlc(t_ns, v) {
  if (!charts) return;
  charts.add('plc', t_ns / 1e9, [num(v.cutter_current_a), num(v.methane_pct)]);
}
const num = (x) => (typeof x === 'number' && Number.isFinite(x) ? x : null);

async function loadHistory(id) {
  const r = await api(`/api/history?machine=${encodeURIComponent(id)}&since_s=${site.history_s}`);
  if (!r.ok || !r.data) return;
  const st = machines[id];
  const cols = r.data.pose_columns;
  const ix = Object.fromEntries(cols.map((c, i) => [c, i]));
  const hist = [];
  for (const row of r.data.pose) {
    const p = { t_ns: row[ix.t_ns], x_m: row[ix.x_m], y_m: row[ix.y_m], z_m: row[ix.z_m],
      heading_deg: row[ix.heading_deg], pitch_deg: row[ix.pitch_deg], roll_deg: row[ix.roll_deg] };
    hist.push(p);
    pushTrail(st, p.x_m, p.y_m, p.z_m);
  }
  st.history = hist.concat(st.history.filter((p) => !hist.length || p.t_ns > hist[hist.length - 1].t_ns));
  if (id === selected) {
    // the charts from the history: the server's guidance of each stored pose (as live frames
    // carry it) and the stored PLC samples
    const gc = r.data.guidance_columns, grows = r.data.guidance || [];
    if (gc) {
      const gi = Object.fromEntries(gc.map((c, i) => [c, i]));
      const roll = Object.fromEntries(hist.map((p) => [p.t_ns, p.roll_deg]));
      for (const row of grows) {
        const g = { transverse_m: row[gi.transverse_m], vertical_m: row[gi.vertical_m], heading_err_deg: row[gi.heading_err_deg], pitch_err_deg: row[gi.pitch_err_deg] };
        chartPose({ t_ns: row[gi.t_ns], roll_deg: roll[row[gi.t_ns]] }, g);
      }
    }
    for (const [t, values] of r.data.plc) chartPlc(t, values);
  }
}

// ------------------------------------------------------------------ history scrubbing
// The slider spans the loaded history of the selected machine (/api/history, then the live
// poses); at its right end the view is live, elsewhere the machine is drawn where it was.
function scrubTo(frac) {
  const st = machines[selected];
  if (!st) return;
  if (frac >= 0.999 || !st.history.length) { st.scrubPose = null; $('scrub-time').textContent = 'live'; twin.scrub = null; applyPose(st); return; }
  const h = st.history;
  const t0 = h[0].t_ns, t1 = h[h.length - 1].t_ns;
  const t = t0 + frac * (t1 - t0);
  let k = 0;
  while (k < h.length - 1 && h[k + 1].t_ns <= t) k++;
  st.scrubPose = h[k];
  twin.scrub = h[k].t_ns;
  $('scrub-time').textContent = `HISTORY ${hms(h[k].t_ns)} (${((t1 - h[k].t_ns) / 1e9).toFixed(0)} s ago)`;
  applyPose(st);
}
$('scrub-range').addEventListener('input', (e) => scrubTo(e.target.value / 1000));
$('scrub-live').onclick = () => { $('scrub-range').value = 1000; scrubTo(1); };

function applyPose(st) {
  const p = shownPose(st);
  if (!p) return;
  st.group.visible = true;
  st.group.position.set(p.x_m, p.y_m, p.z_m);
  setPose(st.group, p.heading_deg, p.pitch_deg, p.roll_deg);
  dirty = true;
}

// ------------------------------------------------------------------ live data
function onPose(f, rxMs) {
  const msg = f.msg;
  const st = machines[msg.machine];
  if (!st) return;
  if (st.pose && msg.t_ns < st.pose.t_ns) return; // older than what is shown
  st.pose = msg;
  st.poseRx = rxMs;
  st.poseLag = (f.rx_ns - msg.t_ns) / 1e6;
  st.guidance = f.extra ? f.extra.guidance : null;
  st.newPose = true;
  st.history.push(msg);
  if (st.history.length > 20000) st.history.splice(0, 10000);
  applyPose(st);
  pushTrail(st, msg.x_m, msg.y_m, msg.z_m);
  if (msg.machine === selected) { chartPose(msg, st.guidance); showPose(); }
}

// the tags' own fixes (TagFix), small markers where the locator puts them
const tagMarkers = {};
const tagMaterial = new THREE.MeshBasicMaterial({ color: 0xb0b0b0 });
function onFix(msg) {
  let m = tagMarkers[msg.tag];
  if (!m) {
    m = tagMarkers[msg.tag] = new THREE.Mesh(new THREE.SphereGeometry(0.035, 8, 6), tagMaterial);
    roadwayGroup.add(m);
  }
  m.position.set(msg.x_m, msg.y_m, msg.z_m);
  dirty = true;
}

function onPlc(f, rxMs) {
  const msg = f.msg;
  const st = machines[msg.machine];
  if (!st) return;
  // plc-collector's outage sample (no values, flag no_communication): the link is lost; the
  // last known values stay on screen, greyed as unknown
  if (msg.flags.includes('no_communication')) {
    st.linkUp = false;
    if (!st.plc) { st.plc = msg; st.plcRx = rxMs; st.plcLag = (f.rx_ns - msg.t_ns) / 1e6; }
    // an empty point: the chart's line breaks here, even for an outage shorter than a gap
    if (msg.machine === selected) { chartPlc(msg.t_ns, {}); showPlc(); }
    return;
  }
  st.linkUp = true; // a sample is a link
  st.plc = msg;
  st.plcRx = rxMs;
  st.plcLag = (f.rx_ns - msg.t_ns) / 1e6;
  const v = msg.values;
  if (typeof v.boom_swing_deg === 'number' || typeof v.boom_lift_deg === 'number') {
    st.boom.rotation.set(0, -(v.boom_lift_deg || 0) * DEG, (v.boom_swing_deg || 0) * DEG, 'ZYX');
    dirty = true;
  }
  if (msg.machine === selected) { chartPlc(msg.t_ns, v); showPlc(); }
}

// plc-collector's Health: <machine>.link_up 0 = its PLC link is down (the values are unknown)
function onHealth(msg) {
  if (msg.service !== 'plc-collector') return;
  for (const [k, v] of Object.entries(msg.counters)) {
    if (!k.endsWith('.link_up')) continue;
    const st = machines[k.slice(0, -8)];
    if (st) st.linkUp = v !== 0;
  }
}

function onResult(msg) {
  const li = document.querySelector(`#cmd-results li[data-command-id="${msg.command_id}"]`);
  if (li) showResult(li, msg);
  const fb = document.querySelector(`#commands .feedback[data-command-id="${msg.command_id}"]`);
  if (fb) showResult(fb, msg);
}

function connect() {
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`;
  ws = new WebSocket(url);
  ws.onopen = () => { wsOpen = true; backoffMs = 500; };
  ws.onmessage = (ev) => {
    const rx = nowMs();
    for (const f of JSON.parse(ev.data)) {
      if (f.kind === 'pose') onPose(f, rx);
      else if (f.kind === 'plc') onPlc(f, rx);
      else if (f.kind === 'fix') onFix(f.msg);
      else if (f.kind === 'cmd_result') onResult(f.msg);
      else if (f.kind === 'health') onHealth(f.msg);
      else if (f.kind === 'alarms') { alarmSnap = f.msg; showAlarms(); }
    }
  };
  ws.onclose = () => {
    wsOpen = false;
    setTimeout(connect, backoffMs); // reconnect, backing off up to 5 s
    backoffMs = Math.min(5000, backoffMs * 2);
  };
  ws.onerror = () => {}; // onclose follows and reconnects
}

function tick() {
  const state = selected ? machineState(selected) : (wsOpen ? 'stale' : 'disconnected');
  twin.state = state;
  const conn = $('conn');
  conn.dataset.state = state;
  const st = machines[selected];
  const age = poseAge(st);
  const lag = st && st.pose ? st.poseLag / 1000 : null;
  const lagging = lag !== null && lag > site.stale_after_s;
  conn.textContent = state === 'live' ? `live · pose ${fmtAge(age)}` : state === 'stale'
    ? (age === null ? 'STALE: no pose yet' : `STALE: pose ${fmtAge(age)} old${lagging ? ` (pipeline lag ${fmtAge(lag)})` : ''}`)
    : 'DISCONNECTED: reconnecting…';
  document.body.classList.toggle('stale', state === 'stale');
  document.body.classList.toggle('disconnected', state === 'disconnected');
  $('pose-panel').dataset.state = state;
  $('guidance-panel').dataset.state = state;
  $('pose-age').textContent = age === null ? '–' : `${fmtAge(age)}${lagging || (lag !== null && lag > 0.5) ? ` (lag ${fmtAge(lag)})` : ''}`;
  for (const opt of $('machine-select').options) {
    const s = machineState(opt.value);
    const a = poseAge(machines[opt.value]);
    opt.textContent = `${opt.value} (${s === 'stale' && a !== null ? `stale ${fmtAge(a)}` : s})`;
  }
  for (const [id, m] of Object.entries(machines)) {
    setGhost(m, machineState(id) !== 'live' || !!m.scrubPose);
    const sel = id === selected;
    if (m.edges.visible !== sel) { m.edges.visible = sel; m.ring.visible = sel; dirty = true; }
    twin.plcState[id] = plcState(id);
  }
  showOverview();
  const ps = plcState(selected);
  const pill = $('plc-pill');
  pill.dataset.state = ps;
  pill.textContent = ps === 'none' ? '' : ps === 'good' ? `PLC ${fmtAge(plcAge(st))}` : ps === 'lost' ? 'PLC LINK LOST' : ps === 'stale' ? `PLC STALE ${fmtAge(plcAge(st))}` : 'PLC BAD';
  if (st && st.plc) showPlc();
  refreshSetpoints();
}

// level 1: every machine, its data state, where it is along the roadway, whether it is on
// course, its alarms; a click selects it
function showOverview() {
  const tbody = $('overview').querySelector('tbody');
  if (tbody.children.length !== site.machines.length) {
    tbody.replaceChildren(...site.machines.map((m) => {
      const tr = document.createElement('tr');
      tr.dataset.machine = m.id;
      tr.innerHTML = '<td class="id"></td><td class="state"></td><td class="chainage"></td><td class="transverse"></td><td class="alarms"></td>';
      tr.children[0].textContent = m.id;
      tr.onclick = () => { const s = $('machine-select'); s.value = m.id; s.dispatchEvent(new Event('change')); };
      return tr;
    }));
  }
  for (const tr of tbody.children) {
    const id = tr.dataset.machine, st = machines[id], g = st.guidance;
    const state = machineState(id), a = poseAge(st);
    tr.classList.toggle('selected', id === selected);
    tr.dataset.state = state;
    tr.children[1].textContent = state === 'stale' && a !== null ? `stale ${fmtAge(a)}` : state;
    tr.children[2].textContent = g ? `${fmt(g.chainage_m, 1)} m` : '–';
    tr.children[3].textContent = g ? `${signed(g.transverse_m, 2)} m` : '–';
    tr.children[3].className = `transverse${g && g.transverse_out ? ' out' : ''}`;
    const mine = alarmSnap.summary.filter((x) => x.machine === id);
    const top = mine.reduce((p, x) => Math.min(p, PRIO_RANK[x.priority]), 9);
    tr.children[4].textContent = mine.length ? `${mine.length}` : '';
    tr.children[4].dataset.priority = top === 9 ? '' : Object.keys(PRIO_RANK)[top];
  }
}

// ------------------------------------------------------------------ login and commands
function showSession() {
  const loggedIn = !!session.user;
  $('user-name').textContent = loggedIn ? `${session.user} (${session.role})` : '';
  $('logout').hidden = !loggedIn;
  $('login-form').hidden = loggedIn;
  renderCommands();
  if (site) showAlarms();
}

function showResult(el, r) {
  el.dataset.status = r.status;
  el.textContent = `${el.dataset.label}: ${r.status}${r.check ? ' [' + r.check + ']' : ''} ${r.message}`;
}

// send, with the feedback beside the control that sent it (and in the list below)
async function sendCommand(target, value, fb) {
  const li = document.createElement('li');
  const label = `${selected} ${target} = ${value}`;
  li.dataset.label = fb.dataset.label = label;
  li.dataset.status = fb.dataset.status = 'pending';
  li.textContent = fb.textContent = `${label}: pending…`;
  $('cmd-results').prepend(li);
  const r = await api('/api/command', { machine: selected, target, value, reason: 'from the twin view' });
  if (r.data && r.data.command_id) li.dataset.commandId = fb.dataset.commandId = r.data.command_id;
  for (const el of [li, fb]) {
    if (r.ok && r.data.result) showResult(el, r.data.result);
    else { el.dataset.status = 'error'; el.textContent = `${label}: ${(r.data && r.data.error) || 'HTTP ' + r.status}`; }
  }
}

// a confirmation beside the control: "<what>  [confirm] [cancel]"
function confirmBox(row, text, onConfirm) {
  for (const old of row.querySelectorAll('.confirm')) old.remove();
  const c = document.createElement('div');
  c.className = 'confirm';
  const span = document.createElement('span');
  span.textContent = text;
  const ok = document.createElement('button');
  ok.type = 'button'; ok.className = 'confirm-ok'; ok.textContent = 'confirm';
  const no = document.createElement('button');
  no.type = 'button'; no.className = 'confirm-cancel'; no.textContent = 'cancel';
  ok.onclick = () => { c.remove(); onConfirm(); };
  no.onclick = () => c.remove();
  c.append(span, ok, no);
  row.append(c);
}

function currentOf(variable) {
  const st = machines[selected];
  const v = st && st.plc && st.plc.values[variable];
  return typeof v === 'number' && plcState(selected) === 'good' ? v : null;
}
const decimals = (t) => (t.type === 'int' ? 0 : t.max - t.min <= 1 ? 3 : 1);
// set-point inputs follow the PLC's current value until the operator edits them
function refreshSetpoints() {
  for (const inp of document.querySelectorAll('#commands input[data-target]')) {
    if (inp.dataset.edited === '1' || document.activeElement === inp) continue;
    const cur = currentOf(inp.dataset.variable);
    const t = JSON.parse(inp.dataset.spec);
    inp.value = cur === null ? '' : cur.toFixed(decimals(t));
    inp.placeholder = cur === null ? 'no current value' : '';
  }
}

function renderCommands() {
  const box = $('commands');
  box.replaceChildren();
  if (!site) return;
  if (!site.commands_enabled) { box.textContent = 'commands are not configured on this server'; return; }
  if (session.role !== 'operator') { box.textContent = 'log in as an operator to command'; return; }
  const m = site.machines.find((x) => x.id === selected);
  const label = (t) => t.name.replaceAll('_', ' ');
  // stop first: large, red, one click, never disabled
  const stops = m.targets.filter((t) => t.type === 'bool' && !t.moves && t.name.startsWith('stop'));
  const others = m.targets.filter((t) => !stops.includes(t));
  for (const t of [...stops, ...others]) {
    const row = document.createElement('div');
    row.className = 'cmd';
    row.dataset.target = t.name;
    const btn = document.createElement('button');
    btn.type = 'button';
    btn.dataset.target = t.name;
    const fb = document.createElement('span');
    fb.className = 'feedback';
    if (t.type === 'bool') {
      const value = t.values[0];
      btn.textContent = label(t).toUpperCase();
      if (stops.includes(t)) {
        btn.className = 'stop';
        btn.onclick = () => sendCommand(t.name, value, fb);
      } else {
        btn.className = t.moves ? 'start' : 'plain';
        btn.onclick = () => (t.moves
          ? confirmBox(row, `${label(t)} on ${selected}? The machine will move.`, () => sendCommand(t.name, value, fb))
          : sendCommand(t.name, value, fb));
      }
      row.append(btn, fb);
    } else {
      const inp = document.createElement('input');
      inp.type = 'number'; inp.min = t.min; inp.max = t.max;
      inp.step = t.type === 'int' ? 1 : (t.max - t.min) / 100;
      inp.dataset.target = t.name; inp.dataset.variable = t.variable; inp.dataset.spec = JSON.stringify(t);
      inp.oninput = () => { inp.dataset.edited = '1'; };
      const unit = document.createElement('span');
      unit.className = 'range';
      unit.textContent = `${t.unit} [${t.min}…${t.max}]`;
      const name = document.createElement('span');
      name.className = 'name';
      name.textContent = label(t);
      btn.textContent = 'set…';
      btn.onclick = () => {
        const x = t.type === 'int' ? parseInt(inp.value, 10) : parseFloat(inp.value);
        if (!Number.isFinite(x) || x < t.min || x > t.max) {
          fb.dataset.status = 'refused';
          fb.textContent = `refused: ${inp.value || 'empty'} is outside ${t.min}…${t.max} ${t.unit} (not sent)`;
          return;
        }
        const cur = currentOf(t.variable);
        const d = decimals(t);
        confirmBox(row, `${label(t)}: ${cur === null ? 'unknown' : cur.toFixed(d)} → ${x.toFixed(d)} ${t.unit}`, () => {
          inp.dataset.edited = '';
          sendCommand(t.name, x, fb);
        });
      };
      row.append(name, inp, unit, btn, fb);
    }
    box.append(row);
  }
  refreshSetpoints();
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
    machines[m.id] = { pose: null, poseRx: 0, poseLag: 0, guidance: null, plc: null, plcRx: 0, plcLag: 0, linkUp: null, newPose: false, history: [], scrubPose: null, ...buildMachine(m) };
    const opt = document.createElement('option');
    opt.value = m.id; opt.textContent = m.id;
    sel.append(opt);
  }
  selected = site.machines.length ? site.machines[0].id : null;
  sel.onchange = () => {
    if (machines[selected]) machines[selected].scrubPose = null;
    $('scrub-range').value = 1000; $('scrub-time').textContent = 'live';
    selected = sel.value;
    charts.clear();
    showPose(); showPlc(); renderCommands();
    loadHistory(selected);
    dirty = true;
  };
  const g = site.guidance;
  charts = twin.charts = new Charts(Math.min(site.history_s, CHART_WINDOW_S), [
    { id: 'offsets', el: $('chart-offsets'), title: 'offsets vs design (dashed: ±tolerance)', unit: 'm', axisLabel: 'offset', gapS: GAP.pose,
      series: [{ label: 'transverse', color: '#d8d8d8' }, { label: 'vertical', color: '#8fb3d9' }],
      bands: [g.tolerance_transverse_m, g.tolerance_vertical_m] },
    { id: 'angles', el: $('chart-angles'), title: 'attitude vs design (dashed: ±tolerance)', unit: '°', axisLabel: 'angle', gapS: GAP.pose,
      series: [{ label: 'heading err', color: '#d8d8d8' }, { label: 'pitch err', color: '#8fb3d9' }, { label: 'roll', color: '#9a9a9a' }],
      bands: [g.tolerance_heading_deg, g.tolerance_pitch_deg] },
    { id: 'plc', el: $('chart-plc'), title: 'cutter and methane (dashed: methane limit)', gapS: Math.max(GAP.plc, site.plc_stale_after_s),
      series: [{ label: 'cutter current', axisLabel: 'current', color: '#d8d8d8', unit: 'A' }, { label: 'methane', axisLabel: 'methane', color: '#8fb3d9', unit: '%', limit: site.methane_limit_pct }] },
  ]);
  renderCommands();
  connect();
  requestAnimationFrame(frame);
  setInterval(tick, 250);
  // the charts end at the data's time now: the newest data time plus its age here
  setInterval(() => {
    const st = machines[selected];
    const a = poseAge(st);
    charts.draw(a === null ? nowMs() / 1000 : st.pose.t_ns / 1e9 + a);
  }, 1000);
  for (const m of site.machines) loadHistory(m.id);
  const a = await api('/api/alarms');
  if (a.ok && a.data) { alarmSnap = a.data; showAlarms(); }
}

(async () => {
  const s = await api('/api/session');
  session = s.data || session;
  twin.viewing = session.viewing;
  showSession();
  if (session.viewing === 'open' || session.user) start();
  else $('conn').textContent = 'log in to view';
})();
