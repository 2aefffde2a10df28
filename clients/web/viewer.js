// The semmap web viewer: lists the maps of the semmapd that serves this page and shows one in 3-D
// through its HTTP API (docs/api.md, "HTTP API"): voxels coloured by their most likely class,
// a legend that hides and shows classes, the state of a clicked voxel, the traversable surface,
// a planned path, and refreshes from the change feed.
//
// Level of detail: the map is cut into square chunks (256 voxels a side, the full height). A
// coarse pass reads the whole map at depth 13 (8 x 8 x 8 voxels a node) so that a first picture
// comes from few voxels; then each chunk in view is read at the finest depth whose voxels
// still cover about two pixels on screen, nearest first, within a budget of voxels in memory.
// Each chunk is one THREE.Points: a voxel is a square splat of its class's exact colour, sized
// to the voxel's projected edge. One vertex a voxel (a box would be 36), which is what keeps
// millions of voxels interactive even on a software renderer.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

// When this module started, since the page's navigation (the first picture's breakdown).
const moduleStartMs = performance.now();
const kTreeDepth = 16;
const kCoarseDepth = 13;
const kChunkVoxels = 256;
const kPageSize = 100000;  // semmapd's default --max-region-page
const kVoxelBudget = 6000000;
const kNoClass = 0xffff;
const kUnlabelledRgb = 0x9a9a9a;

// ---- The API ---------------------------------------------------------------------------------

const query = new URLSearchParams(location.search);
// A token given once in the address (?token=) is kept in this page's memory only and sent as
// `Authorization: Bearer`; it is taken out of the address bar and the history at once.
let token = query.get('token');
if (token !== null) {
  query.delete('token');
  const rest = query.toString();
  history.replaceState(null, '', location.pathname + (rest ? '?' + rest : ''));
}

// The answers index.html's inline script asked for before this module arrived, each taken once.
const prefetch = window.semmapPrefetch || { list: null, pages: new Map(), ready: null };
function takePrefetched(path) {
  if (path === '/api/v1/maps' && prefetch.list) {
    const p = prefetch.list;
    prefetch.list = null;
    return p;
  }
  const p = prefetch.pages.get(path);
  if (p) prefetch.pages.delete(path);
  return p || null;
}

async function api(path, options = {}) {
  const headers = Object.assign({}, options.headers || {});
  if (token) headers['Authorization'] = 'Bearer ' + token;
  const early = !options.method ? takePrefetched(path) : null;
  const response = await (early || fetch(path, Object.assign({}, options, { headers })));
  if (!response.ok) {
    let message = 'HTTP ' + response.status;
    try {
      const body = await response.json();
      message = body.error.code + ': ' + body.error.message;
    } catch (e) { /* not JSON: keep the status */ }
    const error = new Error(message);
    error.status = response.status;
    throw error;
  }
  return response;
}

const enc = encodeURIComponent;
const vec = (v) => v.map((x) => x.toFixed(4)).join(',');

// One page of GET .../voxels (the binary layout of docs/api.md), as typed arrays over the body.
function decodeVoxelPage(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (magic !== 'SMVX' || view.getUint32(4, true) !== 1) throw new Error('not a voxel page');
  const n = view.getUint32(8, true);
  const more = (view.getUint32(12, true) & 1) !== 0;
  const seq = Number(view.getBigUint64(16, true));
  const nextOffset = Number(view.getBigUint64(24, true));
  let at = 32;
  const centres = new Float32Array(buffer, at, 3 * n);
  at += 12 * n;
  const sizes = new Float32Array(buffer, at, n);
  at += 4 * n;
  const classes = new Uint16Array(buffer, at, n);
  at += 2 * n;
  const occupancy = new Uint8Array(buffer, at, n);
  return { n, more, seq, nextOffset, centres, sizes, classes, occupancy };
}

// Every page of a box at `depth`, occupied voxels only, concatenated.
async function fetchVoxels(map, min, max, depth) {
  const parts = [];
  let offset = 0;
  let seq = 0;
  for (;;) {
    const r = await api(`/api/v1/maps/${enc(map)}/voxels?min=${vec(min)}&max=${vec(max)}` +
                        `&depth=${depth}&exclude_free=1&page_size=${kPageSize}&offset=${offset}`);
    const page = decodeVoxelPage(await r.arrayBuffer());
    parts.push(page);
    seq = page.seq;
    offset = page.nextOffset;
    if (!page.more) break;
  }
  return joinVoxels(parts, seq);
}

// ---- The scene -------------------------------------------------------------------------------

const viewEl = document.getElementById('view');
const statusEl = document.getElementById('status');
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
viewEl.appendChild(renderer.domElement);
const rendererReadyMs = performance.now();
// A software renderer (SwiftShader, llvmpipe: no GPU) draws a splat in CPU time, so it gets
// coarser detail: chunks are read at the depth whose voxels cover 4 pixels rather than 2.
const softwareGl = (() => {
  const gl = renderer.getContext();
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : '';
  return /swiftshader|llvmpipe|software/i.test(String(name));
})();
const kMinSplatPx = softwareGl ? 4 : 2;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1c1f24);
const camera = new THREE.PerspectiveCamera(50, 1, 0.1, 20000);
camera.up.set(0, 0, 1);  // maps are z-up
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = false;
const overlay = new THREE.Group();  // traversable surface, path, picked voxel
scene.add(overlay);

function resize() {
  const w = viewEl.clientWidth, h = viewEl.clientHeight;
  renderer.setSize(w, h);
  camera.aspect = w / Math.max(1, h);
  camera.updateProjectionMatrix();
  requestRender();
}
window.addEventListener('resize', resize);

let renderPending = false;
function requestRender() {
  if (renderPending) return;
  renderPending = true;
  requestAnimationFrame(() => {
    renderPending = false;
    renderer.render(scene, camera);
    if (state.map && state.firstPictureMs === null && state.shown > 0) {
      state.firstPictureAt = performance.now();  // since the page's navigation started
      state.firstPictureMs = state.firstPictureAt - state.openedAt;
      setStatus();
    }
  });
}
controls.addEventListener('change', () => { requestRender(); scheduleLod(); });

// While the view moves, a software renderer draws at half the resolution in each direction (a
// quarter of the pixels: its frame time is the splats' pixels, rasterized on the CPU), and the
// full picture comes back once the view has been still for 200 ms. A GPU keeps full resolution.
const kMovingPixelScale = softwareGl ? 0.5 : 1;
let moving = false;
let stillTimer = null;
function setMoving(on) {
  clearTimeout(stillTimer);
  stillTimer = null;
  if (on === moving) return;
  moving = on;
  renderer.setPixelRatio(window.devicePixelRatio * (on ? kMovingPixelScale : 1));
  applyMovingBudget();
  requestRender();
}
controls.addEventListener('start', () => setMoving(true));
controls.addEventListener('end', () => {
  clearTimeout(stillTimer);
  stillTimer = setTimeout(() => setMoving(false), 200);
});

// ---- The state of the open map ---------------------------------------------------------------

const state = {
  maps: [],
  map: null,         // the MapInfo JSON of the open map
  classes: [],       // {id, name, rgb}
  colours: [],       // THREE.Color per class id (linear)
  hidden: new Set(),
  chunks: new Map(), // key "i,j" -> chunk
  chunkEdge: 0,
  seq: 0,
  loads: 0,          // chunk reads in flight
  coarseLoading: false,
  shown: 0,          // instances drawn
  inMemory: 0,       // fine voxels held
  openedAt: 0,
  firstPictureAt: null,
  firstPictureMs: null,
  lastVoxel: null,
  error: null,
  generation: 0,     // bumped when another map is opened: late answers of the old one are dropped
  refreshes: [],     // per refresh from the change feed: boxes changed, chunks read again
};

function setStatus(extra) {
  const parts = [];
  if (state.map) {
    parts.push(`${state.map.name}: ${state.shown.toLocaleString()} voxels drawn, ` +
               `scan ${state.seq} integrated`);
  }
  if (state.firstPictureMs !== null) parts.push(`first picture ${state.firstPictureMs.toFixed(0)} ms`);
  if (state.loads > 0 || state.coarseLoading) parts.push('loading…');
  if (extra) parts.push(extra);
  statusEl.textContent = parts.join('\n');
  statusEl.classList.toggle('error', !!state.error);
  if (state.error) statusEl.textContent += '\n' + state.error;
}

function showError(e) {
  state.error = e.message || String(e);
  setStatus();
}

function depthOfSize(size) {
  return kTreeDepth - Math.round(Math.log2(size / state.map.config.resolution_m));
}

// The chunk (i, j) holding x, y.
function chunkKey(x, y) {
  return `${Math.floor(x / state.chunkEdge)},${Math.floor(y / state.chunkEdge)}`;
}

function chunkAt(key) {
  let c = state.chunks.get(key);
  if (!c) {
    const [i, j] = key.split(',').map(Number);
    const e = state.chunkEdge, ext = state.map.extent;
    c = {
      key,
      min: [i * e, j * e, ext.min[2] - 1],
      max: [(i + 1) * e, (j + 1) * e, ext.max[2] + 1],
      coarse: null,  // the coarse pass's voxels in this chunk
      fine: null,    // voxels read at fineDepth
      fineDepth: 0,
      loading: false,
      stale: false,
      mesh: null,
      index: null,   // instance id -> voxel index of the drawn data
    };
    c.centre = new THREE.Vector3((c.min[0] + c.max[0]) / 2, (c.min[1] + c.max[1]) / 2,
                                 (ext.min[2] + ext.max[2]) / 2);
    c.box = new THREE.Box3(new THREE.Vector3(...c.min), new THREE.Vector3(...c.max));
    state.chunks.set(key, c);
  }
  return c;
}

// The PointsMaterial size that makes a splat cover a voxel of edge `size` m: three scales
// sizes by half the canvas height over the depth, the true projection by the focal length.
function splatSize(size) {
  return size / Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2);
}

// Rebuilds a chunk's splats from its finest data, leaving out hidden classes.
function rebuildChunk(c) {
  const data = c.fine || c.coarse;
  if (c.mesh) {
    overlayRemove(c.mesh);
    state.shown -= c.mesh.userData.count;
    c.mesh.geometry.dispose();
    c.mesh.material.dispose();
    c.mesh = null;
  }
  if (!data || data.n === 0) return;
  const index = new Uint32Array(data.n);
  let count = 0;
  for (let i = 0; i < data.n; ++i) {
    const k = data.classes[i];
    if (!state.hidden.has(k === kNoClass ? -1 : k)) index[count++] = i;
  }
  if (count === 0) return;
  shuffleForPrefixes(index, count);
  const positions = new Float32Array(3 * count);
  const colours = new Float32Array(3 * count);
  const unlabelled = new THREE.Color(kUnlabelledRgb);
  for (let n = 0; n < count; ++n) {
    const i = index[n];
    positions[3 * n] = data.centres[3 * i];
    positions[3 * n + 1] = data.centres[3 * i + 1];
    positions[3 * n + 2] = data.centres[3 * i + 2];
    const k = data.classes[i];
    const col = k === kNoClass || !state.colours[k] ? unlabelled : state.colours[k];
    colours[3 * n] = col.r;
    colours[3 * n + 1] = col.g;
    colours[3 * n + 2] = col.b;
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
  geometry.setAttribute('color', new THREE.BufferAttribute(colours, 3));
  geometry.computeBoundingSphere();
  const size = data.sizes[0];
  const mesh = new THREE.Points(geometry, new THREE.PointsMaterial({
    size: splatSize(size), sizeAttenuation: true, vertexColors: true }));
  mesh.userData = { chunk: c, count, size };
  c.mesh = mesh;
  c.index = index;
  scene.add(mesh);
  state.shown += count;
  if (moving) applyMovingBudget();
}

// Reorders index[0, count) so that a prefix of a half, a quarter, ... a sixteenth is an even
// sample of the whole: every 2nd, 4th, ... 16th voxel of the walk, whose octree order keeps
// neighbours together, so each kept voxel stands for the few beside it. The residues mod 16 in
// bit-reversed order (0, 8, 4, 12, 2, ...), each with its voxels in walk order. A moving view
// draws a prefix of each chunk (applyMovingBudget).
const kResidueOrder = [0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15];
function shuffleForPrefixes(index, count) {
  if (count < 2) return;
  const copy = index.slice(0, count);
  let n = 0;
  for (const r of kResidueOrder) {
    for (let i = r; i < count; i += 16) index[n++] = copy[i];
  }
}

// While the view moves on a software renderer, at most kMovingVoxels splats are drawn: the same
// fraction of every chunk (an even sample, shuffleForPrefixes), each splat larger by the square
// root of what was left out so that surfaces stay closed. The full set comes back when still.
// A software renderer's frame time grows with the splats drawn, their vertices and setup as much
// as their pixels (docs/viewer.md, "Speed").
const kMovingVoxels = softwareGl ? 16000 : Infinity;
function applyMovingBudget() {
  const fraction = moving && state.shown > kMovingVoxels ? kMovingVoxels / state.shown : 1;
  for (const c of state.chunks.values()) {
    if (!c.mesh) continue;
    const { count, size } = c.mesh.userData;
    c.mesh.geometry.setDrawRange(0, fraction < 1 ? Math.ceil(count * fraction) : Infinity);
    c.mesh.material.size = splatSize(size) / Math.sqrt(fraction);
  }
}

function overlayRemove(obj) {
  if (obj.parent) obj.parent.remove(obj);
}

// ---- Opening a map, the coarse pass, the fine chunks -----------------------------------------

async function loadMapList() {
  const r = await api('/api/v1/maps');
  state.maps = (await r.json()).maps;
  const ul = document.getElementById('maps');
  ul.replaceChildren();
  for (const m of state.maps) {
    const li = document.createElement('li');
    li.textContent = `${m.name} (${Number(m.nodes).toLocaleString()} nodes, ` +
                     `${m.config.resolution_m} m)`;
    li.dataset.map = m.name;
    li.addEventListener('click', () => {
      const q = new URLSearchParams(location.search);
      q.set('map', m.name);
      history.replaceState(null, '', '?' + q.toString());
      openMap(m.name).catch(showError);
    });
    ul.appendChild(li);
  }
}

function buildLegend() {
  const ul = document.getElementById('legend');
  ul.replaceChildren();
  for (const c of state.classes) {
    const li = document.createElement('li');
    li.dataset.classId = c.id;
    const sw = document.createElement('span');
    sw.className = 'swatch';
    sw.style.background = '#' + c.rgb.toString(16).padStart(6, '0');
    li.append(sw, document.createTextNode(`${c.id} ${c.name}`));
    li.addEventListener('click', () => setClassVisible(c.id, state.hidden.has(c.id)));
    ul.appendChild(li);
  }
}

function setClassVisible(id, visible) {
  if (visible) state.hidden.delete(id); else state.hidden.add(id);
  for (const li of document.querySelectorAll('#legend li')) {
    li.classList.toggle('hidden', state.hidden.has(Number(li.dataset.classId)));
  }
  for (const c of state.chunks.values()) rebuildChunk(c);
  setStatus();
  requestRender();
}

async function openMap(name) {
  const info = state.maps.find((m) => m.name === name);
  if (!info) throw new Error(`no map '${name}' on this server (or the token may not read it)`);
  state.generation++;
  for (const c of state.chunks.values()) {
    if (!c.mesh) continue;
    overlayRemove(c.mesh);
    c.mesh.geometry.dispose();
    c.mesh.material.dispose();
  }
  overlay.clear();
  Object.assign(state, {
    map: info, chunks: new Map(), hidden: new Set(), shown: 0, inMemory: 0, loads: 0,
    seq: Number(info.scans_integrated || 0), openedAt: performance.now(), firstPictureMs: null,
    firstPictureAt: null,
    error: null, lastVoxel: null, path: null,
  });
  state.classes = (info.schema.classes || []).map((c) => ({ id: c.id, name: c.name, rgb: c.rgb }));
  state.colours = [];
  for (const c of state.classes) state.colours[c.id] = new THREE.Color(c.rgb);
  state.chunkEdge = info.config.resolution_m * kChunkVoxels;
  for (const li of document.querySelectorAll('#maps li')) {
    li.classList.toggle('current', li.dataset.map === name);
  }
  buildLegend();
  document.getElementById('voxel').textContent = 'Click a voxel to see its state.';
  if (!info.extent) {
    setStatus('the map holds no occupied voxel yet');
    watchChanges(state.generation);
    return;
  }
  frame(info.extent);
  // The inline script may be about to ask for the same coarse page: wait for it rather than ask
  // twice (it settles as soon as the map list it read is parsed).
  if (prefetch.ready) await prefetch.ready;
  prefetch.ready = null;
  await loadCoarse(state.generation);
  watchChanges(state.generation);
}

function frame(extent) {
  const min = new THREE.Vector3(...extent.min), max = new THREE.Vector3(...extent.max);
  const centre = min.clone().add(max).multiplyScalar(0.5);
  const size = Math.max(max.x - min.x, max.y - min.y, 1);
  controls.target.copy(centre);
  camera.position.set(centre.x - 0.35 * size, centre.y - 0.75 * size, centre.z + 0.6 * size);
  camera.near = size / 1000;
  camera.far = size * 20;
  camera.updateProjectionMatrix();
  controls.update();
}

// The whole map at the coarse depth (one level coarser for maps of more than a million nodes,
// so that the first picture stays a few ten thousand voxels), bucketed into chunks.
function coarseDepth() {
  return Number(state.map.nodes) > 1000000 ? kCoarseDepth - 1 : kCoarseDepth;
}

async function loadCoarse(generation) {
  const ext = state.map.extent;
  state.coarseLoading = true;
  setStatus();
  const d = await fetchVoxels(state.map.name, [ext.min[0] - 1, ext.min[1] - 1, ext.min[2] - 1],
                              [ext.max[0] + 1, ext.max[1] + 1, ext.max[2] + 1], coarseDepth());
  if (generation !== state.generation) return;
  state.coarseLoading = false;
  state.seq = Math.max(state.seq, d.seq);
  const buckets = new Map();
  for (let i = 0; i < d.n; ++i) {
    const key = chunkKey(d.centres[3 * i], d.centres[3 * i + 1]);
    let b = buckets.get(key);
    if (!b) buckets.set(key, b = []);
    b.push(i);
  }
  for (const c of state.chunks.values()) c.coarse = null;
  for (const [key, idx] of buckets) {
    const c = chunkAt(key);
    const n = idx.length;
    const part = { n, centres: new Float32Array(3 * n), sizes: new Float32Array(n),
                   classes: new Uint16Array(n), occupancy: new Uint8Array(n) };
    idx.forEach((i, k) => {
      part.centres.set(d.centres.subarray(3 * i, 3 * i + 3), 3 * k);
      part.sizes[k] = d.sizes[i];
      part.classes[k] = d.classes[i];
      part.occupancy[k] = d.occupancy[i];
    });
    c.coarse = part;
    if (!c.fine) rebuildChunk(c);
  }
  setStatus();
  requestRender();
  scheduleLod();
}

// The depth a chunk should be drawn at: the finest whose voxels cover >= 2 pixels at the
// chunk's distance, or the coarse pass outside the view.
const frustum = new THREE.Frustum();
function wantedDepth(c) {
  if (!frustum.intersectsBox(c.box)) return coarseDepth();
  const distance = Math.max(c.box.distanceToPoint(camera.position), camera.near);
  const focalPx = viewEl.clientHeight / (2 * Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2));
  const res = state.map.config.resolution_m;
  for (let depth = kTreeDepth; depth > coarseDepth(); --depth) {
    const size = res * Math.pow(2, kTreeDepth - depth);
    if (size * focalPx / distance >= kMinSplatPx) return depth;
  }
  return coarseDepth();
}

let lodTimer = null;
function scheduleLod() {
  if (lodTimer !== null || !state.map || !state.map.extent) return;
  lodTimer = setTimeout(() => { lodTimer = null; updateLod(); }, 120);
}

function updateLod() {
  camera.updateMatrixWorld();
  frustum.setFromProjectionMatrix(new THREE.Matrix4().multiplyMatrices(
      camera.projectionMatrix, camera.matrixWorldInverse));
  const todo = [];
  for (const c of state.chunks.values()) {
    const want = wantedDepth(c);
    if (want === coarseDepth()) {
      // Out of view or far: back to the coarse voxels when memory is short.
      if (c.fine && state.inMemory > kVoxelBudget / 2 && !frustum.intersectsBox(c.box)) {
        state.inMemory -= c.fine.n;
        c.fine = null;
        c.fineDepth = 0;
        rebuildChunk(c);
      }
      continue;
    }
    if (!c.loading && (c.fineDepth !== want || c.stale)) todo.push([c, want]);
  }
  todo.sort((a, b) => a[0].centre.distanceTo(camera.position) -
                      b[0].centre.distanceTo(camera.position));
  const generation = state.generation;
  for (const [c, want] of todo) {
    if (state.loads >= 2) break;
    if (state.inMemory > kVoxelBudget && want > c.fineDepth) continue;
    c.loading = true;
    c.stale = false;
    state.loads++;
    fetchVoxels(state.map.name, c.min, c.max, want).then((d) => {
      if (generation !== state.generation) return;
      state.inMemory += d.n - (c.fine ? c.fine.n : 0);
      c.fine = d;
      c.fineDepth = want;
      state.seq = Math.max(state.seq, d.seq);
      rebuildChunk(c);
      requestRender();
    }).catch(showError).finally(() => {
      if (generation !== state.generation) return;
      c.loading = false;
      state.loads--;
      setStatus();
      scheduleLod();
    });
  }
  setStatus();
}

// ---- The change feed -------------------------------------------------------------------------

// Long polls of GET .../changes: when scans integrate, the chunks that intersect the boxes of
// the tiles they changed are read again (at most every 1.5 s), coarse and fine; the rest stay as
// drawn. A client too far behind the feed's window (tiles_unknown) reads its whole view again.
async function watchChanges(generation) {
  let lastRefresh = 0;
  let boxes = [];
  let everything = false;
  while (generation === state.generation) {
    try {
      const r = await api(`/api/v1/maps/${enc(state.map.name)}/changes?after_seq=${state.seq}` +
                          `&timeout_s=20`);
      const feed = await r.json();
      if (generation !== state.generation) return;
      if (feed.events.length === 0 && !feed.tiles_unknown) continue;
      everything = everything || feed.tiles_unknown;
      for (const ev of feed.events) boxes.push(...(ev.boxes || []));
      const wait = lastRefresh + 1500 - performance.now();
      if (wait > 0) await new Promise((ok) => setTimeout(ok, wait));
      lastRefresh = performance.now();
      state.seq = Math.max(state.seq, feed.integrated_seq);
      const changed = everything ? null : boxes;
      boxes = [];
      everything = false;
      await refreshMap(generation, changed);
    } catch (e) {
      if (generation !== state.generation) return;
      showError(e);
      await new Promise((ok) => setTimeout(ok, 3000));
    }
  }
}

// Whether a chunk's column meets a box [x0, y0, z0, x1, y1, z1].
function chunkMeets(c, b) {
  return c.min[0] < b[3] && b[0] < c.max[0] && c.min[1] < b[4] && b[1] < c.max[1];
}

// Whether voxel i of `d` has its centre in the half-open box b.
function centreIn(d, i, b) {
  const x = d.centres[3 * i], y = d.centres[3 * i + 1], z = d.centres[3 * i + 2];
  return x >= b[0] && x < b[3] && y >= b[1] && y < b[4] && z >= b[2] && z < b[5];
}

// The voxels of `d` whose index passes `keep`, as a new voxel set.
function selectVoxels(d, keep) {
  const idx = [];
  for (let i = 0; i < d.n; ++i) if (keep(i)) idx.push(i);
  const n = idx.length;
  const out = { n, seq: d.seq, centres: new Float32Array(3 * n), sizes: new Float32Array(n),
                classes: new Uint16Array(n), occupancy: new Uint8Array(n) };
  idx.forEach((i, k) => {
    out.centres.set(d.centres.subarray(3 * i, 3 * i + 3), 3 * k);
    out.sizes[k] = d.sizes[i];
    out.classes[k] = d.classes[i];
    out.occupancy[k] = d.occupancy[i];
  });
  return out;
}

// The voxels of several decoded pages (or chunks) as one, in order, with sequence number `seq`.
function joinVoxels(parts, seq) {
  const n = parts.reduce((s, p) => s + p.n, 0);
  const out = { n, seq, centres: new Float32Array(3 * n), sizes: new Float32Array(n),
                classes: new Uint16Array(n), occupancy: new Uint8Array(n) };
  let at = 0;
  for (const p of parts) {
    out.centres.set(p.centres, 3 * at);
    out.sizes.set(p.sizes, at);
    out.classes.set(p.classes, at);
    out.occupancy.set(p.occupancy, at);
    at += p.n;
  }
  return out;
}

// After a change: the listing again (nodes, extent), then the coarse voxels inside each changed
// box (`changed`; null: everything, one coarse pass) read again and put in place of the chunks'
// old ones there, and the fine voxels of the chunks they meet marked stale, so that the level of
// detail reads those again when they are in view. Chunks no box meets are not read at all.
async function refreshMap(generation, changed) {
  const r = await api('/api/v1/maps');
  const maps = (await r.json()).maps;
  const info = maps.find((m) => m.name === state.map.name);
  if (!info || generation !== state.generation) return;
  state.map = Object.assign(info, { extent: info.extent || state.map.extent });
  const ext = state.map.extent;
  if (!ext) return;
  // Chunks span the map's height, which a scan may have grown.
  for (const c of state.chunks.values()) {
    c.min[2] = ext.min[2] - 1;
    c.max[2] = ext.max[2] + 1;
    c.box.min.z = c.min[2];
    c.box.max.z = c.max[2];
  }
  if (changed === null) {
    for (const c of state.chunks.values()) c.stale = c.fine !== null;
    await loadCoarse(generation);
    return;
  }
  // Each distinct box, cut to the map's extent (a tile may be far larger than the map).
  const boxes = new Map();
  for (const b of changed) {
    const lo = [0, 1, 2].map((a) => Math.max(b[a], ext.min[a] - 1));
    const hi = [0, 1, 2].map((a) => Math.min(b[a + 3], ext.max[a] + 1));
    if (lo.some((v, a) => v >= hi[a])) continue;
    const box = [...lo, ...hi];
    boxes.set(box.join(','), box);
  }
  state.coarseLoading = true;
  setStatus();
  let chunksRead = 0;
  try {
    const reads = await Promise.all([...boxes.values()].map(async (b) =>
      [b, await fetchVoxels(state.map.name, b.slice(0, 3), b.slice(3), coarseDepth())]));
    if (generation !== state.generation) return;
    for (const [b, d] of reads) {
      state.seq = Math.max(state.seq, d.seq);
      const inside = selectVoxels(d, (i) => centreIn(d, i, b));
      const buckets = new Map();
      for (let i = 0; i < inside.n; ++i) {
        const key = chunkKey(inside.centres[3 * i], inside.centres[3 * i + 1]);
        if (!buckets.has(key)) buckets.set(key, []);
        buckets.get(key).push(i);
      }
      for (const key of buckets.keys()) chunkAt(key);
      for (const c of state.chunks.values()) {
        if (!chunkMeets(c, b)) continue;
        const idx = new Set(buckets.get(c.key) || []);
        const kept = c.coarse ? selectVoxels(c.coarse, (i) => !centreIn(c.coarse, i, b)) : null;
        const fresh = selectVoxels(inside, (i) => idx.has(i));
        c.coarse = kept ? joinVoxels([kept, fresh], Math.max(kept.seq || 0, fresh.seq || 0))
                        : fresh;
        c.stale = c.fine !== null;
        if (!c.fine) rebuildChunk(c);
        ++chunksRead;
      }
    }
  } finally {
    if (generation === state.generation) state.coarseLoading = false;
  }
  state.refreshes.push({ boxes: boxes.size, chunks: chunksRead });
  setStatus();
  requestRender();
  scheduleLod();
}

// ---- Picking a voxel -------------------------------------------------------------------------

const raycaster = new THREE.Raycaster();

// The voxel drawn under client coordinates (x, y), or null.
function pickAt(clientX, clientY) {
  const rect = renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1,
                                -((clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(ndc, camera);
  // The splats within half a voxel of the ray, nearest along it first.
  let hit = null;
  for (const c of state.chunks.values()) {
    if (!c.mesh) continue;
    raycaster.params.Points.threshold = c.mesh.userData.size / 2;
    for (const h of raycaster.intersectObject(c.mesh, false)) {
      if (!hit || h.distance < hit.distance) hit = h;
    }
  }
  if (!hit) return null;
  const c = hit.object.userData.chunk;
  const data = c.fine || c.coarse;
  const i = c.index[hit.index];
  const k = data.classes[i];
  return {
    centre: [data.centres[3 * i], data.centres[3 * i + 1], data.centres[3 * i + 2]],
    size: data.sizes[i],
    classId: k === kNoClass ? -1 : k,
    point: [hit.point.x, hit.point.y, hit.point.z],
  };
}

async function showVoxel(v) {
  const depth = depthOfSize(v.size);
  const r = await api(`/api/v1/maps/${enc(state.map.name)}/voxel?at=${vec(v.centre)}` +
                      `&depth=${depth}&top_labels=8`);
  const info = await r.json();
  state.lastVoxel = Object.assign(info, { centre: v.centre, size: v.size });
  const el = document.getElementById('voxel');
  const rows = [
    ['class', info.argmax_name === null ? 'no label' : `${info.argmax_name} (${info.argmax})`],
    ['state', info.state],
    ['occupancy', info.occupancy.toFixed(3)],
    ['entropy', `${info.entropy_nats.toFixed(3)} nats`],
    ['centre', v.centre.map((x) => x.toFixed(2)).join(', ')],
    ['size', `${v.size.toFixed(2)} m (depth ${info.depth})`],
  ];
  const table = document.createElement('table');
  for (const [k, val] of rows) {
    const tr = table.insertRow();
    tr.insertCell().textContent = k;
    tr.insertCell().textContent = val;
  }
  for (const l of info.labels) {
    const tr = table.insertRow();
    tr.insertCell().textContent = l.name;
    const td = tr.insertCell();
    const bar = document.createElement('span');
    bar.className = 'bar';
    bar.style.width = `${Math.round(100 * l.prob)}px`;
    td.append(bar, document.createTextNode(` ${l.prob.toFixed(3)}`));
  }
  el.replaceChildren(table);
  el.dataset.label = info.argmax_name === null ? '' : info.argmax_name;
  markVoxel(v);
}

let marker = null;
function markVoxel(v) {
  if (marker) overlayRemove(marker);
  const s = v.size * 1.08;
  marker = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(s, s, s)),
                                  new THREE.LineBasicMaterial({ color: 0xffffff }));
  marker.position.set(...v.centre);
  overlay.add(marker);
  requestRender();
}

// ---- Traversable surface and planned paths ---------------------------------------------------

let planClicks = null;  // null: not planning; else the points clicked so far
let groundClasses = null;

// The traversable cells around the view's target (a box of 80 m), as flat green squares.
async function showTraversable() {
  const t = controls.target;
  const half = 40;
  const body = {
    min: { x: t.x - half, y: t.y - half, z: state.map.extent.min[2] - 1 },
    max: { x: t.x + half, y: t.y + half, z: state.map.extent.max[2] + 1 },
    traversable_only: true,
  };
  const r = await api(`/api/v1/maps/${enc(state.map.name)}/traversable`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body),
  });
  const page = await r.json();
  groundClasses = page.summary.classes;
  const n = page.class_id.length;
  const cell = page.summary.resolution;
  const positions = new Float32Array(3 * n);
  for (let i = 0; i < n; ++i) {
    positions[3 * i] = page.position[3 * i];
    positions[3 * i + 1] = page.position[3 * i + 1];
    positions[3 * i + 2] = page.position[3 * i + 2] + cell * 0.6;
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
  const mesh = new THREE.Points(geometry, new THREE.PointsMaterial({
    color: 0x3ddc84, size: splatSize(cell * 0.8), sizeAttenuation: true, transparent: true,
    opacity: 0.6, depthWrite: false }));
  mesh.name = 'traversable';
  const old = overlay.getObjectByName('traversable');
  if (old) overlayRemove(old);
  overlay.add(mesh);
  document.getElementById('plan-info').textContent =
      `${Number(page.summary.traversable_cells).toLocaleString()} traversable cells ` +
      `(${groundClasses.join(', ')})`;
  requestRender();
  return page;
}

async function planPath(start, goal) {
  if (!groundClasses) await showTraversable();
  const body = {
    start: { x: start[0], y: start[1], z: start[2] + 0.5 },
    goal: { x: goal[0], y: goal[1], z: goal[2] + 0.5 },
    traversable_classes: groundClasses,
    time_limit_s: 2,
  };
  const r = await api(`/api/v1/maps/${enc(state.map.name)}/plan`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body),
  });
  const plan = await r.json();
  state.path = plan;
  const old = overlay.getObjectByName('path');
  if (old) overlayRemove(old);
  const info = document.getElementById('plan-info');
  if (plan.waypoints.length >= 6) {
    const pts = [];
    for (let i = 0; i < plan.waypoints.length; i += 3) {
      pts.push(new THREE.Vector3(plan.waypoints[i], plan.waypoints[i + 1], plan.waypoints[i + 2]));
    }
    const line = new THREE.Line(new THREE.BufferGeometry().setFromPoints(pts),
                                new THREE.LineBasicMaterial({ color: 0xff3030 }));
    line.name = 'path';
    overlay.add(line);
  }
  info.textContent = `${plan.status.replace('STATUS_', '').toLowerCase()}: ` +
                     `${(plan.length_m || 0).toFixed(1)} m` +
                     (plan.explanation ? ` (${plan.explanation})` : '');
  requestRender();
  return plan;
}

document.getElementById('traversable-btn').addEventListener('click', () => {
  if (state.map && state.map.extent) showTraversable().catch(showError);
});
const planButton = document.getElementById('plan-btn');
planButton.addEventListener('click', () => {
  planClicks = planClicks === null ? [] : null;
  planButton.classList.toggle('active', planClicks !== null);
  document.getElementById('plan-info').textContent =
      planClicks === null ? '' : 'Click the start voxel, then the goal voxel.';
});

// A click (not a drag) picks a voxel: its state, or a point of the path being planned.
let downAt = null;
renderer.domElement.addEventListener('pointerdown', (e) => { downAt = [e.clientX, e.clientY]; });
renderer.domElement.addEventListener('pointerup', (e) => {
  if (!downAt || Math.hypot(e.clientX - downAt[0], e.clientY - downAt[1]) > 4) return;
  const v = pickAt(e.clientX, e.clientY);
  if (!v) return;
  if (planClicks !== null) {
    planClicks.push(v.centre);
    markVoxel(v);
    if (planClicks.length === 2) {
      const [a, b] = planClicks;
      planClicks = null;
      planButton.classList.remove('active');
      planPath(a, b).catch(showError);
    }
    return;
  }
  showVoxel(v).catch(showError);
});

// ---- The test hook ---------------------------------------------------------------------------

function idle() {
  if (!state.map) return false;
  if (state.coarseLoading || state.loads > 0 || lodTimer !== null) return false;
  if (!state.map.extent) return true;
  camera.updateMatrixWorld();
  frustum.setFromProjectionMatrix(new THREE.Matrix4().multiplyMatrices(
      camera.projectionMatrix, camera.matrixWorldInverse));
  for (const c of state.chunks.values()) {
    const want = wantedDepth(c);
    if (want !== coarseDepth() && (c.fineDepth !== want || c.stale) &&
        !(state.inMemory > kVoxelBudget && want > c.fineDepth)) {
      return false;
    }
  }
  return true;
}

// What the browser test (and a curious user in the console) may ask: the view's state, where a
// world point is on screen, what a click there would hit, and the view moved or classes toggled.
window.semmapViewer = {
  idle,
  get error() { return state.error; },
  get map() { return state.map && state.map.name; },
  get classes() { return state.classes; },
  get shown() { return state.shown; },
  get seq() { return state.seq; },
  get refreshes() { return state.refreshes; },
  get firstPictureMs() { return state.firstPictureMs; },
  get firstPictureSinceNavigationMs() { return state.firstPictureAt; },
  // Since navigation: the module started, the renderer was made, the map was opened.
  get timings() {
    return { moduleStartMs, rendererMs: rendererReadyMs, openedMs: state.openedAt };
  },
  // Turns the camera about the target by `degrees` over `frames` frames, each rendered; the
  // frame intervals in ms (what interactivity feels like while orbiting). `movingView` (default
  // true) draws them as a drag of the view does (setMoving); false at full resolution.
  async orbitFrames(frames, degrees, movingView = true) {
    setMoving(movingView);
    const times = [];
    let last = performance.now();
    for (let i = 0; i < frames; ++i) {
      const offset = camera.position.clone().sub(controls.target);
      offset.applyAxisAngle(new THREE.Vector3(0, 0, 1), THREE.MathUtils.degToRad(degrees / frames));
      camera.position.copy(controls.target).add(offset);
      camera.lookAt(controls.target);
      await new Promise((ok) => requestAnimationFrame(() => {
        renderer.render(scene, camera);
        renderer.getContext().finish();
        ok();
      }));
      const now = performance.now();
      times.push(now - last);
      last = now;
    }
    setMoving(false);
    return times;
  },
  get lastVoxel() { return state.lastVoxel; },
  get path() { return state.path; },
  project(p) {
    const v = new THREE.Vector3(...p).project(camera);
    const rect = renderer.domElement.getBoundingClientRect();
    return { x: rect.left + (v.x + 1) / 2 * rect.width, y: rect.top + (1 - v.y) / 2 * rect.height };
  },
  pickAt,
  lookAt(target, distance) {
    controls.target.set(...target);
    camera.position.set(target[0] - 0.15 * distance, target[1] - 0.3 * distance,
                        target[2] + 0.94 * distance);
    controls.update();
    requestRender();
    scheduleLod();
  },
  setClassVisible,
  showTraversable: () => showTraversable().then((p) => Number(p.summary.traversable_cells)),
  planPath,
  render() {
    renderer.render(scene, camera);
  },
};

// ---- Start -----------------------------------------------------------------------------------

async function main() {
  resize();
  await loadMapList();
  const wanted = query.get('map') || (state.maps.length > 0 ? state.maps[0].name : null);
  if (wanted) await openMap(wanted);
  else setStatus('no maps on this server yet');
}
main().catch(showError);
