// facemocap viewer: plays the morph-target weights animation of one GLB written by facemocap_jax.
// Loaded as an inline ES module by facemocap_jax.viewer.viewer_html; `three` and
// `facemocap/addons` resolve through the page's import map (data: URLs of the vendored files).
// The page's first (classic) script has already created window.facemocap = {ready, errors}.
import * as THREE from 'three';
import { GLTFLoader, OrbitControls } from 'facemocap/addons';

const fm = window.facemocap;
const $ = (id) => document.getElementById(id);

const MARKER_KINDS = [
  { prefix: 'marker:', key: 'captured', color: 0xff8c00 },  // captured markers: orange
  { prefix: 'solved:', key: 'solved', color: 0x00c8ff },    // solved surface points: cyan
];
// viridis, 9 stops (sRGB; converted to linear below, as three.js expects vertex colours)
const RAMP_SRGB = [
  [0.267, 0.005, 0.329], [0.279, 0.175, 0.483], [0.230, 0.322, 0.546], [0.173, 0.449, 0.558],
  [0.128, 0.567, 0.551], [0.153, 0.680, 0.504], [0.361, 0.785, 0.388], [0.668, 0.862, 0.196],
  [0.993, 0.906, 0.144],
];
const RAMP = RAMP_SRGB.map(([r, g, b]) => {
  const c = new THREE.Color().setRGB(r, g, b, THREE.SRGBColorSpace);
  return [c.r, c.g, c.b];
});

function rampColor(x, out, k) {
  const s = Math.min(Math.max(x, 0), 1) * (RAMP.length - 1);
  const i = Math.min(Math.floor(s), RAMP.length - 2);
  const f = s - i, a = RAMP[i], b = RAMP[i + 1];
  out[k] = a[0] + f * (b[0] - a[0]);
  out[k + 1] = a[1] + f * (b[1] - a[1]);
  out[k + 2] = a[2] + f * (b[2] - a[2]);
}

function base64Bytes(text) {
  const bin = atob(text.replace(/\s+/g, ''));
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

function fail(err) {
  const msg = String((err && (err.stack || err.message)) || err);
  fm.errors.push(msg);
  const box = $('fm-error');
  box.textContent = 'viewer error: ' + msg;
  box.style.display = 'block';
}

function readJSON(id) {
  const el = $(id);
  const text = el ? el.textContent.trim() : '';
  return text ? JSON.parse(text) : null;
}

// ---------------------------------------------------------------- renderer, camera, lights
const view = $('fm-view');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1e2226);
const camera = new THREE.PerspectiveCamera(30, 1, 0.001, 1000);
scene.add(camera);
scene.add(new THREE.HemisphereLight(0xffffff, 0x3a3f44, 1.6));
const keyLight = new THREE.DirectionalLight(0xffffff, 1.8);
keyLight.position.set(0.4, 0.6, 1.0);  // follows the camera
camera.add(keyLight);
const controls = new OrbitControls(camera, renderer.domElement);

function render() {
  renderer.render(scene, camera);
}

function resize() {
  const w = Math.max(view.clientWidth, 1), h = Math.max(view.clientHeight, 1);
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}
controls.addEventListener('change', render);
window.addEventListener('resize', resize);

// ---------------------------------------------------------------- state filled by load()
const state = {
  mixer: null, actions: [], t0: 0, rate: 30, nFrames: 1, frame: 0, time: 0,
  playing: false, last: 0, morphMeshes: [], markers: { captured: [], solved: [] },
  colourMode: 'none', dispScale: 0, errorScale: 0, vertexError: null,
};

function frameTime(i) {
  return state.t0 + i / state.rate;
}

function applyTime(t) {
  state.time = t;
  if (state.mixer) {
    for (const a of state.actions) a.time = t;
    state.mixer.update(0);  // deltaTime 0: evaluate at exactly a.time (no looping, no clamping)
  }
  scene.updateMatrixWorld(true);
  updateColours();
  updateLabel();
  updateCurves();
  render();
}

function updateLabel() {
  const t = state.frame / state.rate;
  $('fm-label').textContent = `frame ${state.frame} / ${state.nFrames}  ${t.toFixed(3)} s`;
  $('fm-scrub').value = String(state.frame);
}

// ---------------------------------------------------------------- vertex colours
function displacementMagnitudes(mesh, influences, out) {
  const targets = mesh.geometry.morphAttributes.position || [];
  const n = mesh.geometry.attributes.position.count;
  const dx = new Float32Array(n), dy = new Float32Array(n), dz = new Float32Array(n);
  const relative = mesh.geometry.morphTargetsRelative;
  const base = mesh.geometry.attributes.position;
  for (let j = 0; j < targets.length; j++) {
    const w = influences[j];
    if (!w) continue;
    const d = targets[j];
    for (let v = 0; v < n; v++) {
      let x = d.getX(v), y = d.getY(v), z = d.getZ(v);
      if (!relative) { x -= base.getX(v); y -= base.getY(v); z -= base.getZ(v); }
      dx[v] += w * x; dy[v] += w * y; dz[v] += w * z;
    }
  }
  let max = 0;
  for (let v = 0; v < n; v++) {
    const m = Math.hypot(dx[v], dy[v], dz[v]);
    if (out) out[v] = m;
    if (m > max) max = m;
  }
  return max;
}

function setColourMode(mode) {
  if (mode === 'error' && !state.vertexError) mode = 'none';
  state.colourMode = mode;
  $('fm-colour').value = mode;
  for (const mesh of state.morphMeshes) {
    const mat = mesh.material, ud = mesh.userData.fm;
    const on = mode !== 'none' || ud.fileColours;
    if (mode === 'none' && ud.fileColours) mesh.geometry.setAttribute('color', ud.fileColours);
    else if (mode !== 'none') mesh.geometry.setAttribute('color', ud.colours);
    if (mat.vertexColors !== on) { mat.vertexColors = on; mat.needsUpdate = true; }
    mat.color.copy(mode === 'none' ? ud.baseColor : new THREE.Color(0xffffff));
  }
  updateColours();
  updateLegend();
  render();
}

function updateColours() {
  if (state.colourMode === 'none') return;
  for (const mesh of state.morphMeshes) {
    const ud = mesh.userData.fm, n = ud.mags.length, rgb = ud.colours.array;
    let scale;
    if (state.colourMode === 'displacement') {
      displacementMagnitudes(mesh, mesh.morphTargetInfluences, ud.mags);
      scale = state.dispScale;
    } else {
      const err = state.vertexError;
      const row = Array.isArray(err[0]) ? err[Math.min(state.frame, err.length - 1)] : err;
      for (let v = 0; v < n; v++) ud.mags[v] = row[v] || 0;
      scale = state.errorScale;
    }
    for (let v = 0; v < n; v++) rampColor(scale > 0 ? ud.mags[v] / scale : 0, rgb, 3 * v);
    ud.colours.needsUpdate = true;
  }
}

function updateLegend() {
  const mm = (x) => (1000 * x).toPrecision(3);
  const box = $('fm-legend');
  if (state.colourMode === 'displacement') box.textContent = `0 \u2013 ${mm(state.dispScale)} mm`;
  else if (state.colourMode === 'error') box.textContent = `0 \u2013 ${state.errorScale.toPrecision(3)} mm`;
  else box.textContent = '';
  box.style.display = box.textContent ? 'inline-block' : 'none';
}

// ---------------------------------------------------------------- markers
function addMarkerSpheres(root, radius) {
  const geom = new THREE.SphereGeometry(radius, 12, 8);
  root.traverse((obj) => {
    const name = obj.userData.name || obj.name || '';
    for (const kind of MARKER_KINDS) {
      if (!name.startsWith(kind.prefix)) continue;
      const mat = new THREE.MeshBasicMaterial({ color: kind.color });
      const sphere = new THREE.Mesh(geom, mat);
      sphere.name = 'fm-marker-sphere';
      obj.add(sphere);
      state.markers[kind.key].push(sphere);
    }
  });
}

function setMarkers(on) {
  $('fm-markers').checked = !!on;
  for (const key in state.markers) for (const s of state.markers[key]) s.visible = !!on;
  render();
}

// ---------------------------------------------------------------- ARKit curves panel
// The curves come computed from Python (facemocap_jax.arkit.to_arkit): #fm-curves-info holds
// the rows (names, groups, in display order) and #fm-curves-data one byte per frame and row
// (frame-major, value = byte / scale). The page only shows the row of the current frame.
const curves = { n: 0, rows: 0, scale: 255, bytes: null, names: [], fills: [], values: [],
  shown: false, row: -1 };

function buildCurves() {
  const info = readJSON('fm-curves-info');
  if (!info) return;
  const bytes = base64Bytes($('fm-curves-data').textContent);
  const n = info.names.length;
  if (!n || bytes.length !== n * info.frames) {
    throw new Error(`curves: ${bytes.length} bytes for ${n} curves x ${info.frames} frames`);
  }
  Object.assign(curves, { n, rows: info.frames, scale: info.scale, bytes, names: info.names });
  const panel = $('fm-curves');
  let group = null;
  for (let i = 0; i < n; i++) {
    if (info.groups[i] !== group) {
      group = info.groups[i];
      const head = document.createElement('h3');
      head.textContent = group;
      panel.appendChild(head);
    }
    const row = document.createElement('div');
    row.className = 'fm-curve';
    row.dataset.curve = info.names[i];
    const name = document.createElement('span'), track = document.createElement('span');
    const fill = document.createElement('span'), value = document.createElement('span');
    name.className = 'fm-curve-name'; name.textContent = info.names[i];
    track.className = 'fm-curve-track'; fill.className = 'fm-curve-fill';
    value.className = 'fm-curve-value';
    track.appendChild(fill);
    row.append(name, track, value);
    panel.appendChild(row);
    curves.fills.push(fill); curves.values.push(value);
  }
  $('fm-curves-toggle').style.display = 'inline-block';
  curves.shown = window.innerWidth >= 480;  // a narrow frame keeps the face: hidden to start
  panel.style.display = curves.shown ? 'block' : 'none';
  $('fm-curves-toggle').setAttribute('aria-pressed', String(curves.shown));
}

function curveRow() {
  return Math.min(state.frame, curves.rows - 1);
}

function updateCurves() {
  if (!curves.n || !curves.shown) return;
  const row = curveRow();
  if (row === curves.row) return;
  curves.row = row;
  for (let i = 0; i < curves.n; i++) {
    const x = curves.bytes[row * curves.n + i] / curves.scale;
    curves.fills[i].style.width = `${(100 * x).toFixed(1)}%`;
    curves.values[i].textContent = x.toFixed(2);
  }
}

function setCurves(on) {
  if (!curves.n) return false;
  curves.shown = !!on;
  $('fm-curves').style.display = curves.shown ? 'block' : 'none';
  $('fm-curves-toggle').setAttribute('aria-pressed', String(curves.shown));
  curves.row = -1;
  updateCurves();
  resize();  // the 3D view takes the panel's width back (or gives it up)
  return curves.shown;
}

// ---------------------------------------------------------------- playback
function setFrame(i) {
  const n = state.nFrames;
  i = Math.round(Number(i));
  if (!Number.isFinite(i)) i = 0;
  state.frame = Math.min(Math.max(i, 0), n - 1);
  applyTime(frameTime(state.frame));
  return state.frame;
}

function tick(now) {
  if (!state.playing) return;
  const dt = Math.min(Math.max(now - state.last, 0) / 1000, 0.25);
  state.last = now;
  const span = state.nFrames / state.rate;  // one frame period past the last frame, then wrap
  let t = state.time - state.t0 + dt;
  if (t >= span) t %= span;
  state.frame = Math.min(Math.floor(t * state.rate + 1e-6), state.nFrames - 1);
  applyTime(state.t0 + Math.min(t, (state.nFrames - 1) / state.rate));
  requestAnimationFrame(tick);
}

function play() {
  if (state.playing || state.nFrames < 2) return;
  state.playing = true;
  $('fm-play').textContent = '\u275a\u275a';
  state.last = performance.now();
  requestAnimationFrame(tick);
}

function pause() {
  state.playing = false;
  $('fm-play').textContent = '\u25b6';
}

// ---------------------------------------------------------------- load
function takeInfo(json) {
  const scenes = json.scenes || [];
  const candidates = [
    json.asset && json.asset.extras, scenes[json.scene || 0] && scenes[json.scene || 0].extras,
  ];
  for (const extras of candidates) if (extras && extras.facemocap) return extras.facemocap;
  return {};
}

function frameCamera(box) {
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  const fov = THREE.MathUtils.degToRad(camera.fov);
  const fit = Math.max(size.y, size.x / Math.max(camera.aspect, 1e-3));
  const dist = (0.5 * fit) / Math.tan(0.5 * fov) * 1.25 + 0.5 * size.z;
  camera.near = dist / 100;
  camera.far = dist * 100;
  const az = 0.45, el = 0.15;  // a three-quarter view from the front (+Z), a little above
  camera.position.set(centre.x + dist * Math.sin(az) * Math.cos(el), centre.y + dist * Math.sin(el),
    centre.z + dist * Math.cos(az) * Math.cos(el));
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
}

function onLoad(gltf) {
  const json = gltf.parser.json;
  const info = takeInfo(json);
  const root = gltf.scene;
  scene.add(root);

  root.traverse((obj) => {
    if (obj.isMesh && obj.morphTargetInfluences && obj.geometry.morphAttributes.position) {
      const n = obj.geometry.attributes.position.count;
      const colours = new THREE.BufferAttribute(new Float32Array(3 * n), 3);
      obj.userData.fm = {
        mags: new Float32Array(n), colours, baseColor: obj.material.color.clone(),
        fileColours: obj.geometry.getAttribute('color') || null,
      };
      state.morphMeshes.push(obj);
    }
  });

  // timing: the take's rate and frame count from the file, else from the weights track
  const clips = gltf.animations || [];
  let t0 = Infinity, t1 = -Infinity, weightsTrack = null;
  for (const clip of clips) {
    for (const track of clip.tracks) {
      if (!track.times.length) continue;
      t0 = Math.min(t0, track.times[0]);
      t1 = Math.max(t1, track.times[track.times.length - 1]);
      if (!weightsTrack && track.name.endsWith('.morphTargetInfluences')) weightsTrack = track;
    }
  }
  if (!Number.isFinite(t0)) { t0 = 0; t1 = 0; }
  let rate = Number(info.rate);
  if (!(rate > 0)) {
    const times = weightsTrack ? weightsTrack.times : null;
    rate = times && times.length > 1 ? (times.length - 1) / (times[times.length - 1] - times[0]) : 30;
  }
  let nFrames = Math.round(Number(info.n_frames));
  if (!(nFrames >= 1)) nFrames = Math.round((t1 - t0) * rate) + 1;
  state.rate = rate; state.nFrames = nFrames; state.t0 = t0;
  if (clips.length) {
    state.mixer = new THREE.AnimationMixer(root);
    state.actions = clips.map((clip) => { const a = state.mixer.clipAction(clip); a.play(); return a; });
  }

  // markers: spheres sized from the face
  const faceBox = new THREE.Box3();
  for (const m of state.morphMeshes) faceBox.expandByObject(m);
  const box = faceBox.isEmpty() ? new THREE.Box3().setFromObject(root) : faceBox;
  const diag = box.isEmpty() ? 1 : box.getSize(new THREE.Vector3()).length();
  addMarkerSpheres(root, 0.007 * diag);
  const nCaptured = state.markers.captured.length, nSolved = state.markers.solved.length;
  $('fm-markers-label').style.display = nCaptured + nSolved ? '' : 'none';
  const count = $('fm-marker-count');
  for (const [cls, n, what] of [['fm-cap', nCaptured, 'captured'], ['fm-sol', nSolved, 'solved']]) {
    if (!n) continue;
    const dot = document.createElement('span');
    dot.className = cls; dot.textContent = '\u25cf';
    count.append(dot, ` ${n} ${what} `);
  }

  // colour scales: largest displacement over (up to) 64 evenly spaced frames; the report's error
  const samples = Math.min(nFrames, 64);
  let dispScale = 0;
  for (let s = 0; s < samples; s++) {
    const i = samples > 1 ? Math.round((s * (nFrames - 1)) / (samples - 1)) : 0;
    if (state.mixer) { for (const a of state.actions) a.time = frameTime(i); state.mixer.update(0); }
    for (const m of state.morphMeshes) {
      dispScale = Math.max(dispScale, displacementMagnitudes(m, m.morphTargetInfluences, null));
    }
  }
  state.dispScale = dispScale;
  const report = readJSON('fm-report');
  if (report && report.vertex_error_mm && state.morphMeshes.length) {
    state.vertexError = report.vertex_error_mm;
    let top = 1e-9;
    for (const x of state.vertexError.flat()) if (x > top) top = x;
    state.errorScale = Number(report.vertex_error_max_mm) || top;
    const opt = document.createElement('option');
    opt.value = 'error'; opt.textContent = 'error (report)';
    $('fm-colour').appendChild(opt);
  }
  if (report) $('fm-report-text').textContent = JSON.stringify(report, null, 1).slice(0, 20000);
  else $('fm-report-box').style.display = 'none';
  if (!state.morphMeshes.length) $('fm-colour').disabled = true;
  buildCurves();

  const scrub = $('fm-scrub');
  scrub.max = String(nFrames - 1);
  scrub.addEventListener('input', () => { pause(); setFrame(scrub.value); });
  $('fm-play').addEventListener('click', () => (state.playing ? pause() : play()));
  $('fm-markers').addEventListener('change', (e) => setMarkers(e.target.checked));
  $('fm-colour').addEventListener('change', (e) => setColourMode(e.target.value));
  $('fm-curves-toggle').addEventListener('click', () => setCurves(!curves.shown));
  window.addEventListener('keydown', (e) => {
    if (e.target && e.target.tagName === 'SELECT') return;
    if (e.key === ' ') { e.preventDefault(); state.playing ? pause() : play(); }
    else if (e.key === 'ArrowRight') { pause(); setFrame(state.frame + 1); }
    else if (e.key === 'ArrowLeft') { pause(); setFrame(state.frame - 1); }
    else if ((e.key === 'c' || e.key === 'C') && !e.ctrlKey && !e.metaKey && !e.altKey) {
      setCurves(!curves.shown);
    }
  });

  resize();
  frameCamera(box);
  setColourMode(state.colourMode);
  setFrame(0);

  Object.assign(fm, {
    nFrames, rate,
    markerCount: { captured: nCaptured, solved: nSolved },
    setFrame, play, pause, setMarkers, setColourMode, setCurves,
    curveNames: curves.names.slice(),  // [] when the take has no ARKit curves
    curveValues: () => (curves.n ? Array.from(curves.bytes.subarray(curveRow() * curves.n,
      (curveRow() + 1) * curves.n), (q) => q / curves.scale) : []),
    project: (x, y, z) => {  // world point -> CSS pixels in the canvas
      const p = new THREE.Vector3(x, y, z).project(camera), r = renderer.domElement.getBoundingClientRect();
      return [r.left + (p.x + 1) / 2 * r.width, r.top + (1 - p.y) / 2 * r.height];
    },
    influences: () => state.morphMeshes.map((m) => Array.from(m.morphTargetInfluences)),
    render,
  });
  Object.defineProperties(fm, {
    frame: { get: () => state.frame, enumerable: true },
    playing: { get: () => state.playing, enumerable: true },
    curvesShown: { get: () => curves.shown, enumerable: true },
  });
  requestAnimationFrame(() => { render(); fm.ready = true; });
}

try {
  resize();
  const bytes = base64Bytes($('fm-glb').textContent);
  // nothing from the network (as the page's Content-Security-Policy says too): a GLB may refer
  // only to itself, data: and blob: URLs (GLTFLoader makes blob: URLs of embedded images);
  // any other URI is refused here, before a request is made, and reported in fm.errors
  const manager = new THREE.LoadingManager();
  manager.setURLModifier((url) => {
    if (/^(data|blob):/i.test(url)) return url;
    fm.errors.push('refused to load an external URI: ' + url);
    return 'data:,';
  });
  new GLTFLoader(manager).parse(bytes.buffer, '', (gltf) => {
    try { onLoad(gltf); } catch (err) { fail(err); }
  }, fail);
} catch (err) {
  fail(err);
}
