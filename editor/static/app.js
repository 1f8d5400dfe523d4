// meshfim edit: two panels, one camera; a face brush on the left mesh; the server decides.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const COLORS = { base: new THREE.Color(0xb4b4b4), target: new THREE.Color(0x2f66e0),
                 context: new THREE.Color(0xa8c8ff), hover: new THREE.Color(0xf0c040) };
// the server's per-launch token, inside the page it served: other sites' pages cannot read it
const TOKEN = document.querySelector('meta[name="meshfim-token"]').content;
const api = async (path, body) => {
  const r = await fetch(path, body === undefined ? {} : { method: 'POST', headers: { 'Content-Type': 'application/json', 'X-Meshfim-Token': TOKEN }, body: JSON.stringify(body) });
  const j = await r.json();
  if (!r.ok) throw new Error(j.error || r.statusText);
  return j;
};
const status = (msg) => { $('status').textContent = msg; };

// --- geometry: polygon faces fanned into triangles, with a triangle -> face map ------------
function buildGeometry(mesh) {
  const V = mesh.vertices, F = mesh.faces;
  const pos = [], tri2face = [];
  F.forEach((f, i) => {
    const c = f.filter((x) => x >= 0);
    for (let k = 1; k + 1 < c.length; k++) {
      for (const v of [c[0], c[k], c[k + 1]]) pos.push(V[v][0], V[v][1], V[v][2]);
      tri2face.push(i);
    }
  });
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.Float32BufferAttribute(pos, 3));
  g.setAttribute('color', new THREE.Float32BufferAttribute(new Float32Array(pos.length).fill(0.7), 3));
  g.computeVertexNormals();
  g.computeBoundingSphere();
  return { geometry: g, tri2face: Int32Array.from(tri2face), nFaces: F.length };
}

function faceAdjacency(faces) {           // for the instant local brush preview only
  const edge = new Map(), adj = faces.map(() => []);
  faces.forEach((f, i) => {
    const c = f.filter((x) => x >= 0);
    c.forEach((a, k) => {
      const b = c[(k + 1) % c.length], key = a < b ? a + ',' + b : b + ',' + a;
      if (edge.has(key)) { const j = edge.get(key); adj[i].push(j); adj[j].push(i); } else edge.set(key, i);
    });
  });
  return adj;
}

function bfs(adj, seeds, rings) {
  const seen = new Set(seeds);
  let front = [...seeds];
  for (let r = 0; r < rings; r++) {
    const next = [];
    for (const f of front) for (const g of adj[f]) if (!seen.has(g)) { seen.add(g); next.push(g); }
    front = next;
  }
  return seen;
}

function makeView(container, geometry) {
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  container.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x1d1f23);
  const front = new THREE.Mesh(geometry, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.FrontSide, flatShading: true }));
  const back = new THREE.Mesh(geometry, new THREE.MeshBasicMaterial({ color: 0x7a1414, side: THREE.BackSide }));
  scene.add(front, back, new THREE.AmbientLight(0xffffff, 0.55));
  return { renderer, scene, front, back, container };
}

// --- the page ----------------------------------------------------------------------------
const state = { mesh: null, selection: [], context: [], hover: new Set(), stroke: [], strokeFaces: new Set(),
                painting: false, erase: false, patch: null, lastStroke: null, busy: false, moveMs: [], frames: 0 };
let left, right, camera, L, adj;

async function loadMesh() {
  state.mesh = await api('/api/mesh');
  L = buildGeometry(state.mesh);
  adj = faceAdjacency(state.mesh.faces);
  if (left) left.scene.remove(left.front, left.back);
  if (!left) left = makeView($('left'), L.geometry);
  else { left.front.geometry = L.geometry; left.back.geometry = L.geometry; left.scene.add(left.front, left.back); }
  clearPatch();
  recolor();
}

function recolor() {
  const col = L.geometry.getAttribute('color');
  const role = new Uint8Array(L.nFaces);
  state.context.forEach((f) => { role[f] = 2; });
  state.selection.forEach((f) => { role[f] = 1; });
  state.hover.forEach((f) => { role[f] = 3; });
  state.strokeFaces.forEach((f) => { role[f] = 3; });
  const pick = [COLORS.base, COLORS.target, COLORS.context, COLORS.hover];
  for (let t = 0; t < L.tri2face.length; t++) {
    const c = pick[role[L.tri2face[t]]];
    for (let k = 0; k < 3; k++) col.setXYZ(3 * t + k, c.r, c.g, c.b);
  }
  col.needsUpdate = true;
}

function applyState(s) {
  state.selection = s.selection; state.context = s.context;
  $('accept').disabled = $('reject').disabled = !s.pending;
  recolor();
}

const raycaster = new THREE.Raycaster();
function pickAt(clientX, clientY) {
  const r = left.renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
  raycaster.setFromCamera(ndc, camera);
  left.front.material.side = $('backface').checked ? THREE.FrontSide : THREE.DoubleSide;
  const hit = raycaster.intersectObject(left.front, false)[0];
  left.front.material.side = THREE.FrontSide;
  return hit ? { face: L.tri2face[hit.faceIndex], point: hit.point.toArray() } : null;
}

function brushRadius() { return Number($('size').value) * (L.geometry.boundingSphere.radius / 20); }

function footprint(hit) {        // local preview of what the server will select
  if ($('mode').value === '2d') return bfs(adj, [hit.face], Number($('size').value));
  const out = new Set(), c = new THREE.Vector3(...hit.point), rad = brushRadius();
  const V = state.mesh.vertices;
  state.mesh.faces.forEach((f, i) => {
    const cs = f.filter((x) => x >= 0), m = new THREE.Vector3();
    cs.forEach((v) => m.add(new THREE.Vector3(...V[v])));
    if (m.multiplyScalar(1 / cs.length).distanceTo(c) <= rad) out.add(i);
  });
  return out;
}

async function commitStroke() {
  if (!state.stroke.length) return;
  const mode = $('mode').value;
  const body = mode === '2d'
    ? { mode, faces: state.stroke.map((h) => h.face), rings: Number($('size').value) }
    : { mode, centers: state.stroke.map((h) => h.point), radius: brushRadius() };
  body.erase = state.erase;
  if ($('backface').checked) body.eye = camera.position.toArray();
  state.stroke = []; state.strokeFaces = new Set();
  try {
    const r = await api('/api/stroke', body);
    state.lastStroke = { request: body, status: r.status, stroke: r.stroke, selection: r.selection };
    applyState(r);
    status(r.status === 'orphan' ? 'orphan stroke: not connected to the selection, not added'
      : `${r.status}: ${r.selection.length} target faces, ${r.context.length} context faces`);
  } catch (e) { status('error: ' + e.message); }
}

function clearPatch() {
  if (state.patch) { left.scene.remove(state.patch); state.patch = null; }
}

async function run(label, fn) {
  if (state.busy) return;
  state.busy = true; status(label + '...');
  try { await fn(); } catch (e) { status('error: ' + e.message); }
  state.busy = false;
}

async function main() {
  await loadMesh();
  const ref = buildGeometry(await api('/api/reference'));
  right = makeView($('right'), ref.geometry);
  ref.geometry.getAttribute('color').array.fill(0.75);
  const bs = ref.geometry.boundingSphere;
  camera = new THREE.PerspectiveCamera(40, 1, bs.radius / 100, bs.radius * 100);
  camera.position.copy(bs.center).add(new THREE.Vector3(0.6, 0.5, 1).normalize().multiplyScalar(bs.radius * 2.8));
  const lights = [left, right].map((v) => { const d = new THREE.DirectionalLight(0xffffff, 1.4); v.scene.add(d); return d; });
  const controlsL = new OrbitControls(camera, left.renderer.domElement);
  controlsL.mouseButtons = { LEFT: null, MIDDLE: THREE.MOUSE.PAN, RIGHT: THREE.MOUSE.ROTATE };
  const controlsR = new OrbitControls(camera, right.renderer.domElement);
  controlsL.target.copy(bs.center); controlsR.target.copy(bs.center);
  const sync = (a, b) => a.addEventListener('change', () => { b.target.copy(a.target); });
  sync(controlsL, controlsR); sync(controlsR, controlsL);
  controlsL.update(); controlsR.update();

  const resize = () => {
    for (const v of [left, right]) {
      const w = v.container.clientWidth, h = v.container.clientHeight;
      v.renderer.setSize(w, h, false);
      camera.aspect = w / h;
    }
    camera.updateProjectionMatrix();
  };
  window.addEventListener('resize', resize);
  resize();
  const frame = () => {
    for (const [v, d] of [[left, lights[0]], [right, lights[1]]]) {
      d.position.copy(camera.position);
      v.renderer.render(v.scene, camera);
    }
    state.frames++;
    requestAnimationFrame(frame);
  };
  frame();

  const canvas = left.renderer.domElement;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('pointerdown', (e) => {
    if (e.button !== 0) return;
    state.painting = true; state.erase = e.shiftKey; state.stroke = []; state.strokeFaces = new Set();
    const h = pickAt(e.clientX, e.clientY);
    if (h) { state.stroke.push(h); footprint(h).forEach((f) => state.strokeFaces.add(f)); recolor(); }
  });
  canvas.addEventListener('pointermove', (e) => {
    const t0 = performance.now();
    const h = pickAt(e.clientX, e.clientY);
    if (state.painting && h) {
      const last = state.stroke[state.stroke.length - 1];
      if (!last || last.face !== h.face) state.stroke.push(h);
      footprint(h).forEach((f) => state.strokeFaces.add(f));
    }
    state.hover = !state.painting && h ? footprint(h) : new Set();
    recolor();
    state.moveMs.push(performance.now() - t0);      // brush feedback cost (bench/editor_bench.mjs)
    if (state.moveMs.length > 200) state.moveMs.shift();
  });
  window.addEventListener('pointerup', async (e) => {
    if (e.button !== 0 || !state.painting) return;
    state.painting = false;
    await commitStroke();
  });
  canvas.addEventListener('pointerleave', () => { state.hover = new Set(); recolor(); });

  $('width').addEventListener('change', async () => applyState(await api('/api/context', { width: Number($('width').value) })));
  $('clear').onclick = () => run('clear', async () => { applyState(await api('/api/clear', {})); status('selection cleared'); });
  $('regenerate').onclick = () => run('regenerating', async () => {
    const r = await api('/api/regenerate', { samples: 4 });
    clearPatch();
    const allV = state.mesh.vertices.concat(r.patch.vertices);
    const geo = buildGeometry({ vertices: allV, faces: r.patch.faces }).geometry;
    geo.getAttribute('color').array.fill(0.45);
    state.patch = new THREE.Group();
    state.patch.add(new THREE.Mesh(geo, new THREE.MeshLambertMaterial({ color: 0x49c06a, flatShading: true, side: THREE.FrontSide,
      polygonOffset: true, polygonOffsetFactor: -2 })));
    state.patch.add(new THREE.Mesh(geo, new THREE.MeshBasicMaterial({ color: 0x7a1414, side: THREE.BackSide })));
    left.scene.add(state.patch);
    $('accept').disabled = $('reject').disabled = false;
    status(`patch: ${r.patch.faces.length} faces, boundary vertices matched ${r.matched}/${r.boundary}, `
      + `overflow ${(100 * r.overflow).toFixed(1)}%`);
  });
  $('accept').onclick = () => run('accepting', async () => { const s = await api('/api/accept', {}); await loadMesh(); applyState(s); status('accepted'); });
  $('reject').onclick = () => run('rejecting', async () => { const s = await api('/api/reject', {}); clearPatch(); applyState(s); status('rejected'); });
  $('undo').onclick = () => run('undo', async () => { const s = await api('/api/undo', {}); await loadMesh(); applyState(s); status('undone'); });
  $('redo').onclick = () => run('redo', async () => { const s = await api('/api/redo', {}); await loadMesh(); applyState(s); status('redone'); });
  $('save').onclick = () => run('saving', async () => { const r = await api('/api/save', {}); status('saved ' + r.saved); });

  applyState(await api('/api/state'));
  $('width').value = String((await api('/api/state')).width);
  status(`${L.nFaces} faces; paint with the left button`);
  window.meshfim = { state, pickAt, ready: true,
                     shown: () => ({ faces: L.nFaces, drawn: left.scene.children.includes(left.front) && left.front.geometry === L.geometry }) };
}

main().catch((e) => status('error: ' + e.message));
