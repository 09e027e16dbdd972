// Dataset page: upload (a class per file, progress per file), start an analysis, follow progress without a reload.
import { api, apiJson, apiKey, authHeaders, el, say } from "./common.js";

const root = document.getElementById("dataset");
const datasetId = root.dataset.datasetId;
const STATUSES = ["queued", "computing", "done", "failed"];

// ---- upload --------------------------------------------------------------------------------------------------
const filesInput = document.getElementById("upload-files");
const list = document.getElementById("upload-list");
const listBody = list.querySelector("tbody");

function fileRows() {
  return [...listBody.querySelectorAll("tr")];
}

const MESH = /\.(off|obj|ply|stl|glb|xyz)$/i;
let chosen = [];  // [{file, label}] in upload order

function showChosen() {
  listBody.replaceChildren();
  chosen.forEach(({ file, label }, i) => {
    const input = el("input", { class: "label-input", maxlength: 200, value: label, "aria-label": `class of ${file.name}` });
    const bar = el("progress", { max: 1, value: 0 });
    const state = el("span", { class: "muted state" });
    listBody.append(el("tr", { "data-index": i }, el("td", { text: file.name }), el("td", {}, input), el("td", {}, bar, " ", state)));
  });
  list.hidden = chosen.length === 0;
}

filesInput.addEventListener("change", () => {
  const common = document.getElementById("upload-label-all").value.trim();
  chosen = [...filesInput.files].map((file) => ({ file, label: common }));
  showChosen();
});

// CSV rows as Python's csv module reads them (RFC 4180): a quoted field may hold commas, line breaks and "" for
// a quote, so "a,b" stays one field.
function csvRows(text) {
  const rows = [];
  let row = [], field = "", quoted = false;
  for (let i = 0; i < text.length; i++) {
    const c = text[i];
    if (quoted) {
      if (c === '"' && text[i + 1] === '"') { field += '"'; i++; }
      else if (c === '"') quoted = false;
      else field += c;
    } else if (c === '"') quoted = true;
    else if (c === ",") { row.push(field); field = ""; }
    else if (c === "\n" || c === "\r") {
      if (c === "\r" && text[i + 1] === "\n") i++;
      row.push(field); rows.push(row); row = []; field = "";
    } else field += c;
  }
  if (field || row.length) { row.push(field); rows.push(row); }
  return rows.filter((r) => r.some((cell) => cell.trim()));
}

// labels.csv of a folder: "file,class" rows, paths relative to the folder (as `scalescope upload` reads them).
function parseLabels(text) {
  const labels = new Map();
  const rows = csvRows(text);
  const header = (rows.shift() || []).map((h) => h.trim().toLowerCase());
  const fileAt = header.indexOf("file");
  const classAt = header.indexOf("class");
  if (fileAt < 0 || classAt < 0) return labels;
  for (const cells of rows) {
    if (cells.length > Math.max(fileAt, classAt)) labels.set(cells[fileAt].trim().replace(/^\.\//, ""), cells[classAt].trim());
  }
  return labels;
}

document.getElementById("upload-folder").addEventListener("change", async (event) => {
  const files = [...event.target.files];
  const relative = (file) => file.webkitRelativePath.split("/").slice(1).join("/");
  const csv = files.find((file) => relative(file) === "labels.csv");
  const labels = csv ? parseLabels(await csv.text()) : new Map();
  const meshes = files.filter((file) => MESH.test(file.name));
  // With labels.csv: exactly its files, in its order (as `scalescope upload`); without: every mesh file, sorted.
  const byPath = new Map(meshes.map((file) => [relative(file), file]));
  chosen = labels.size
    ? [...labels].filter(([path]) => byPath.has(path)).map(([path, label]) => ({ file: byPath.get(path), label }))
    : meshes.sort((a, b) => relative(a).localeCompare(relative(b))).map((file) => ({ file, label: "" }));
  showChosen();
  say("upload-message", `${chosen.length} mesh file(s) in the folder${labels.size ? ", classes from labels.csv" : ""}`);
});

document.getElementById("upload-apply-label").addEventListener("click", () => {
  const value = document.getElementById("upload-label-all").value.trim();
  for (const input of listBody.querySelectorAll(".label-input")) input.value = value;
});

const UPLOADS_IN_FLIGHT = 4;

function uploadOne(file, label, row) {
  // XMLHttpRequest: fetch() has no upload progress events.
  return new Promise((resolve) => {
    const xhr = new XMLHttpRequest();
    const bar = row.querySelector("progress");
    const state = row.querySelector(".state");
    xhr.open("POST", `/api/v1/datasets/${datasetId}/meshes`);
    for (const [name, value] of Object.entries(authHeaders())) xhr.setRequestHeader(name, value);
    xhr.upload.addEventListener("progress", (event) => {
      if (event.lengthComputable) bar.value = event.loaded / event.total;
    });
    xhr.addEventListener("load", () => {
      let body = {};
      try { body = JSON.parse(xhr.responseText); } catch (_) { /* not JSON */ }
      if (xhr.status === 202) {
        bar.value = 1;
        row.dataset.meshId = body.id;
        state.replaceChildren(el("a", { href: `/meshes/${body.id}`, text: "queued" }));
        resolve(true);
      } else {
        state.textContent = body.detail || `error ${xhr.status}`;
        state.className = "error state";
        resolve(false);
      }
    });
    xhr.addEventListener("error", () => { state.textContent = "network error"; resolve(false); });
    const data = new FormData();
    data.append("file", file, file.name);
    if (label) data.append("label", label);
    data.append("repair", document.getElementById("upload-repair").checked ? "true" : "false");
    data.append("laplacian", document.getElementById("upload-laplacian").value);
    xhr.send(data);
  });
}

document.getElementById("upload-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const files = chosen.map((c) => c.file);
  if (!files.length) { say("upload-message", "choose one or more mesh files first", "error"); return; }
  if (!apiKey()) { say("upload-message", "enter your API key (top right) first", "error"); return; }
  // Up to UPLOADS_IN_FLIGHT requests at a time (the form's data-in-flight, default 4), one class per lane: the
  // files of a class go one after the other, so positions within each class (which define its folds) follow the
  // file order, as `scalescope upload` keeps them. A file already queued by an earlier submit is skipped, so
  // submitting again after an error resumes with the files that failed.
  const inFlight = Math.max(1, Number(event.target.dataset.inFlight) || UPLOADS_IN_FLIGHT);
  const rows = fileRows();
  const todo = files.map((file, i) => i).filter((i) => !rows[i].dataset.meshId);
  const done = files.length - todo.length;
  const classes = new Map();  // label -> indices in file order
  for (const i of todo) {
    const label = rows[i].querySelector(".label-input").value.trim();
    if (!classes.has(label)) classes.set(label, []);
    classes.get(label).push(i);
  }
  const queue = [...classes.entries()];
  const lanes = Math.min(inFlight, queue.length);
  say("upload-message", `uploading ${todo.length} file(s), ${lanes} at a time…`);
  let ok = 0;
  let next = 0;
  async function lane() {
    while (next < queue.length) {
      const [label, indices] = queue[next++];
      for (const i of indices) if (await uploadOne(files[i], label, rows[i])) ok++;
    }
  }
  await Promise.all(Array.from({ length: lanes }, lane));
  const total = ok + done;
  say("upload-message", `${total} of ${files.length} uploaded` + (total < files.length ? " (submit again to retry the rest)" : ""),
      total === files.length ? "ok" : "error");
  refresh();
});

// ---- analyses -------------------------------------------------------------------------------------------------
document.getElementById("analysis-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  say("analysis-message", "starting…");
  try {
    const analysis = await apiJson(`/api/v1/datasets/${datasetId}/analyses`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ use_finished: document.getElementById("analysis-use-finished").checked }),
    });
    location.assign(`/analyses/${analysis.id}`);
  } catch (error) {
    say("analysis-message", error.message, "error");
  }
});

async function refreshAnalyses() {
  for (const item of document.querySelectorAll("#analyses li[data-analysis-id]")) {
    if (!["queued", "running"].includes(item.dataset.status)) continue;
    const a = await apiJson(`/api/v1/analyses/${item.dataset.analysisId}`);
    item.dataset.status = a.status;
    const chip = item.querySelector(".chip");
    chip.textContent = a.status;
    chip.className = `chip status-${a.status}`;
    item.querySelector(".muted").textContent =
      a.status === "failed" ? (a.error || "") : a.status === "done" ? "done" : `${a.stage || ""} ${Math.round(100 * a.progress)}%`;
  }
}

// ---- following the meshes -------------------------------------------------------------------------------------
function meshRow(m) {
  const link = el("a", { href: `/meshes/${m.id}`, text: m.name });
  return el("tr", { "data-mesh-id": m.id },
    el("td", { class: "num", text: m.position }),
    el("td", {}, link),
    el("td", { text: m.label || "" }),
    el("td", {}, el("span", { class: `chip status-${m.status}`, text: m.status })),
    el("td", { class: "num", text: m.n_vertices ?? "" }),
    el("td", { class: "num", text: m.n_faces ?? "" }),
    el("td", { class: "flags", text: [((m.quality || {}).flags || []).join(", "), m.repair ? "repair" : "",
      m.laplacian && m.laplacian !== "cotan" ? m.laplacian : ""].filter(Boolean).join(" · ") }),
    el("td", { class: "reason", text: m.error || "" }));
}

let lastCounts = "";
async function refresh() {
  try {
    const dataset = await apiJson(`/api/v1/datasets/${datasetId}`);
    for (const s of [...STATUSES, "total"]) {
      const node = document.querySelector(`#counts [data-count='${s}']`);
      if (!node) continue;
      node.textContent = dataset.counts[s];
      if (s !== "total") node.classList.toggle("zero", dataset.counts[s] === 0);
    }
    const signature = JSON.stringify(dataset.counts);
    if (signature !== lastCounts) {
      lastCounts = signature;
      const params = new URLSearchParams({ page: root.dataset.page, per_page: root.dataset.perPage });
      if (root.dataset.status) params.set("status", root.dataset.status);
      if (root.dataset.class) params.set("class", root.dataset.class);
      if (root.dataset.flag) params.set("flag", root.dataset.flag);
      const page = await apiJson(`/api/v1/datasets/${datasetId}/meshes?${params}`);
      document.querySelector("#meshes tbody").replaceChildren(...page.items.map(meshRow));
      const status = new Map(page.items.map((m) => [String(m.id), m.status]));
      for (const row of listBody.querySelectorAll("tr[data-mesh-id]")) {
        const link = row.querySelector(".state a");
        if (link && status.has(row.dataset.meshId)) link.textContent = status.get(row.dataset.meshId);
      }
      const pages = Math.max(1, Math.ceil(page.total / page.per_page));
      document.getElementById("pager-state").textContent = `page ${page.page} of ${pages} · ${page.total} meshes`;
    }
    await refreshAnalyses();
  } catch (error) {
    if (error.status !== 401) console.warn("refresh failed:", error.message);
  }
}

lastCounts = "";
setInterval(refresh, 2000);
