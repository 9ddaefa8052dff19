// facemocap live viewer: the databank face driven by the shape weights streamed over a
// websocket (facemocap_jax/live/_view.py). window.facemocapLive: frames, lastFrame, ready,
// errors, mouthBox() (the mouth markers' screen box, CSS pixels).
import * as THREE from "three";

const cfg = JSON.parse(document.getElementById("facemocap-live").textContent);
const hud = document.getElementById("hud");
const state = { frames: 0, lastFrame: -1, ready: false, errors: [], mouthBox: null };
window.facemocapLive = state;
window.addEventListener("error", (e) => state.errors.push(String(e.message || e)));

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setSize(window.innerWidth, window.innerHeight);
document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x202124);
const camera = new THREE.PerspectiveCamera(30, window.innerWidth / window.innerHeight, 0.01, 1e5);
let header = null;
let mesh = null;

function build(buf) {
  const v = header.n_vertices, f = header.n_faces, k = header.n_shapes;
  const neutral = new Float32Array(buf, 0, v * 3);
  const faces = new Uint32Array(buf, v * 12, f * 3);
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(neutral, 3));
  geo.setIndex(new THREE.BufferAttribute(faces, 1));
  const morphs = [];
  for (let i = 0; i < k; i++) {
    const d = new Float32Array(buf, v * 12 + f * 12 + i * v * 12, v * 3);
    morphs.push(new THREE.BufferAttribute(d, 3));
  }
  geo.morphAttributes.position = morphs;
  geo.morphTargetsRelative = true;
  geo.computeBoundingSphere();
  mesh = new THREE.Mesh(geo, new THREE.MeshNormalMaterial({ flatShading: true }));
  mesh.morphTargetInfluences = new Array(k).fill(0);
  scene.add(mesh);
  const s = geo.boundingSphere;
  camera.position.set(s.center.x, s.center.y, s.center.z + 1.1 * s.radius / Math.sin(Math.PI / 12));
  camera.lookAt(s.center);
  camera.updateMatrixWorld();
  state.ready = true;
  hud.textContent = "connected";
  renderer.render(scene, camera);
}

state.mouthBox = () => {
  if (!header || !header.mouth.length) return null;
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  for (const p of header.mouth) {
    const q = new THREE.Vector3(p[0], p[1], p[2]).project(camera);
    const x = (q.x + 1) / 2 * window.innerWidth, y = (1 - q.y) / 2 * window.innerHeight;
    x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y);
  }
  return [x0, y0, x1, y1];
};

const ws = new WebSocket(cfg.ws);
ws.binaryType = "arraybuffer";
ws.onerror = () => state.errors.push("websocket error");
ws.onclose = () => { hud.textContent = "disconnected (" + state.frames + " frames)"; };
ws.onmessage = (ev) => {
  try {
    if (typeof ev.data === "string") { header = JSON.parse(ev.data); return; }
    if (!mesh) { build(ev.data); return; }
    const w = new Float32Array(ev.data);
    for (let i = 1; i < w.length; i++) mesh.morphTargetInfluences[i - 1] = w[i];
    state.lastFrame = w[0];
    state.frames += 1;
    hud.textContent = "frame " + w[0];
    renderer.render(scene, camera);
  } catch (e) {
    state.errors.push(String(e));
  }
};
