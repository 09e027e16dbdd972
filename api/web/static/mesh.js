// Mesh page: the mesh in 3D (three.js, orbit controls) coloured by a per-vertex signature at the chosen scale,
// and its nearest shapes as thumbnails under the chosen weights.
import * as THREE from "./vendor/three/three.module.min.js";
import { OrbitControls } from "./vendor/three/OrbitControls.js";
import { api, apiJson, el, keyedImages, say } from "./common.js";

const root = document.getElementById("mesh");
const meshId = root.dataset.meshId;
const canvas = document.getElementById("viewer-canvas");
const state = document.getElementById("viewer-state");
const kindSelect = document.getElementById("signature-kind");
const slider = document.getElementById("signature-scale");
const sliderLabel = document.getElementById("signature-scale-label");

// Viridis at 9 stops, linearly interpolated (matplotlib's colormap, the one of the report's figures).
const VIRIDIS = [[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141], [39, 173, 129],
  [92, 200, 99], [170, 220, 50], [253, 231, 37]];
function viridis(t) {
  const x = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(x), VIRIDIS.length - 2);
  const f = x - i;
  return VIRIDIS[i].map((c, k) => (c + f * (VIRIDIS[i + 1][k] - c)) / 255);
}

function percentiles(values, lo, hi) {
  const sorted = Float32Array.from(values).sort();
  const at = (p) => sorted[Math.min(sorted.length - 1, Math.max(0, Math.round(p * (sorted.length - 1))))];
  return [at(lo), at(hi)];
}

let renderer, scene, camera, controls, geometry, colours;

function draw() {
  renderer.render(scene, camera);
  canvas.dataset.frames = String(Number(canvas.dataset.frames || 0) + 1);
}

function resize() {
  const width = canvas.parentElement.clientWidth;
  const height = Math.round(width * 0.75);
  renderer.setSize(width, height, true);
  camera.aspect = width / height;
  camera.updateProjectionMatrix();
  draw();
}

async function loadGeometry() {
  const buffer = await (await api(`/api/v1/meshes/${meshId}/geometry`)).arrayBuffer();
  const header = new DataView(buffer, 0, 8);
  const n = header.getUint32(0, true);
  const m = header.getUint32(4, true);
  const positions = new Float32Array(buffer, 8, 3 * n);
  const faces = new Uint32Array(buffer, 8 + 12 * n, 3 * m);
  geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  geometry.setIndex(new THREE.BufferAttribute(faces, 1));
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();
  const { center, radius } = geometry.boundingSphere;
  geometry.translate(-center.x, -center.y, -center.z);
  colours = new Float32Array(3 * n).fill(0.75);
  geometry.setAttribute("color", new THREE.BufferAttribute(colours, 3));

  renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0xffffff, 1);
  scene = new THREE.Scene();
  const material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.8, metalness: 0.0,
    side: THREE.DoubleSide, flatShading: false });
  scene.add(new THREE.Mesh(geometry, material));
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  const light = new THREE.DirectionalLight(0xffffff, 1.5);
  camera = new THREE.PerspectiveCamera(35, 4 / 3, radius / 100, radius * 100);
  camera.position.set(0, 0, radius * 3.2);
  camera.add(light);
  light.position.set(1, 1, 2);
  scene.add(camera);
  controls = new OrbitControls(camera, canvas);
  controls.addEventListener("change", draw);
  window.addEventListener("resize", resize);
  resize();
  return n;
}

let requested = 0;
async function colourBy(kind, scale) {
  const ticket = ++requested;
  sliderLabel.textContent = String(scale);
  const response = await api(`/api/v1/meshes/${meshId}/signature?descriptor=${encodeURIComponent(kind)}&scale=${scale}&format=binary`);
  const values = new Float32Array(await response.arrayBuffer());
  if (ticket !== requested) return;  // a newer slider position is on its way
  const [lo, hi] = percentiles(values, 0.05, 0.95);
  const span = hi > lo ? hi - lo : 1;
  for (let i = 0; i < values.length; i++) {
    const [r, g, b] = viridis(hi > lo ? (values[i] - lo) / span : 0.5);
    colours[3 * i] = r; colours[3 * i + 1] = g; colours[3 * i + 2] = b;
  }
  geometry.attributes.color.needsUpdate = true;
  const scaleValue = response.headers.get("X-Scale-Value");
  const what = kind === "HKS" ? "t" : kind === "WKS" ? "e" : "scale";
  sliderLabel.textContent = scaleValue && scaleValue !== "None" ? `${scale} (${what} = ${Number(scaleValue).toPrecision(3)})` : String(scale);
  document.getElementById("colorbar-min").textContent = lo.toPrecision(3);
  document.getElementById("colorbar-max").textContent = hi.toPrecision(3);
  draw();
  canvas.dataset.scale = String(scale);
  canvas.dataset.kind = kind;
}

async function startViewer() {
  if (root.dataset.hasFile !== "true") { state.textContent = "a descriptor-only shape: no geometry to show"; return; }
  try {
    await loadGeometry();
  } catch (error) {
    state.textContent = `cannot show the mesh: ${error.message}`;
    return;
  }
  if (root.dataset.hasSpectrum !== "true") {
    state.textContent = `no signature yet (status ${root.dataset.status}): shown uncoloured`;
    slider.disabled = true;
    kindSelect.disabled = true;
    canvas.dataset.scale = "none";
    return;
  }
  const update = () => colourBy(kindSelect.value, Number(slider.value)).catch((e) => { state.textContent = e.message; });
  slider.addEventListener("input", update);
  kindSelect.addEventListener("change", update);
  await update();
}

// ---- nearest shapes -------------------------------------------------------------------------------------------
const weights = document.getElementById("neighbours-weights");
weights.addEventListener("change", () => {
  document.getElementById("neighbours-custom-row").hidden = weights.value !== "custom";
});

async function showNeighbours() {
  const list = document.getElementById("neighbours");
  const params = new URLSearchParams({
    k: document.getElementById("neighbours-k").value,
    descriptor: document.getElementById("neighbours-kind").value,
    weights: weights.value === "custom" ? document.getElementById("neighbours-custom").value.trim() : weights.value,
  });
  say("neighbours-message", "searching…");
  try {
    const result = await apiJson(`/api/v1/meshes/${meshId}/neighbors?${params}`);
    list.replaceChildren(...result.neighbors.map((n) => el("li", {},
      el("a", { href: `/meshes/${n.id}`, title: `${n.name} · distance ${n.distance.toPrecision(4)}` },
        el("img", { src: `/api/v1/meshes/${n.id}/thumbnail.png`, alt: n.name, width: 120, height: 120, loading: "lazy" }),
        el("span", { class: "thumb-name", text: n.name }),
        el("span", { class: "thumb-meta", text: `${n.class ?? "—"} · d=${n.distance.toPrecision(3)}` })))));
    say("neighbours-message", `${result.neighbors.length} of ${result.collection_size - 1} shapes · ${result.parameters} · ${result.weights.kind} weights`);
    await keyedImages(list);
  } catch (error) {
    list.replaceChildren();
    say("neighbours-message", error.message, "error");
  }
}

document.getElementById("neighbours-form").addEventListener("submit", (event) => { event.preventDefault(); showNeighbours(); });
startViewer();
if (root.dataset.status === "done") showNeighbours();
