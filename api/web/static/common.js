// Shared by every page: the API key (sessionStorage of this tab only), fetch helpers, small DOM helpers.
const KEY = "scalescope.apiKey";

export function apiKey() {
  return sessionStorage.getItem(KEY) || "";
}

export function authHeaders(extra = {}) {
  const key = apiKey();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : { ...extra };
}

// fetch() against the API with the key; resolves to the Response, throws an Error with the problem's detail.
export async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: authHeaders(options.headers || {}) });
  if (!response.ok) {
    let detail = `${response.status} ${response.statusText}`;
    try {
      const problem = await response.json();
      if (problem && problem.detail) detail = problem.detail;
    } catch (_) { /* not a problem document */ }
    const error = new Error(detail);
    error.status = response.status;
    throw error;
  }
  return response;
}

export async function apiJson(path, options = {}) {
  return (await api(path, options)).json();
}

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (name === "text") node.textContent = value;
    else if (name === "class") node.className = value;
    else node.setAttribute(name, value === true ? "" : String(value));
  }
  for (const child of children) node.append(child);
  return node;
}

export function say(id, text, kind = "") {
  const node = document.getElementById(id);
  if (!node) return;
  node.textContent = text;
  node.className = `message ${kind}`;
}

export const readsNeedKey = document.body.dataset.readRequiresKey === "true";

// Images of the API when reads need a key: fetched with the key and shown from a blob: URL.
export async function keyedImages(root = document) {
  if (!readsNeedKey) return;
  for (const img of root.querySelectorAll("img[src^='/api/'], img[src^='/analyses/']")) {
    const src = img.getAttribute("src");
    img.removeAttribute("src");
    try {
      const blob = await (await api(src)).blob();
      img.src = URL.createObjectURL(blob);
    } catch (_) { img.alt = `${img.alt} (not loaded)`; }
  }
}

function showKeyState() {
  const state = document.getElementById("key-state");
  const forget = document.getElementById("key-forget");
  const key = apiKey();
  if (!state) return;
  state.textContent = key ? `key ${key.slice(0, 6)}… in this tab` : "no API key";
  forget.hidden = !key;
}

const form = document.getElementById("key-form");
if (form && !form.dataset.bound) {
  form.dataset.bound = "1";
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    const input = document.getElementById("key-input");
    const value = input.value.trim();
    if (value) sessionStorage.setItem(KEY, value);
    input.value = "";
    showKeyState();
    document.dispatchEvent(new CustomEvent("scalescope:key"));
  });
  document.getElementById("key-forget").addEventListener("click", () => {
    sessionStorage.removeItem(KEY);
    showKeyState();
  });
}
showKeyState();
keyedImages();
