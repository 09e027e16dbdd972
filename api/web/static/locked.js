// Reads need a key on this server: fetch this page with the key, then show it and run its scripts.
import { apiKey, authHeaders } from "./common.js";

async function load() {
  const state = document.getElementById("locked-state");
  if (!apiKey()) return;
  state.textContent = "loading with your key…";
  const response = await fetch(location.href, { headers: authHeaders() });
  if (!response.ok) {
    state.textContent = response.status === 401 ? "this key was refused (401)" : `error ${response.status}`;
    return;
  }
  const doc = new DOMParser().parseFromString(await response.text(), "text/html");
  document.title = doc.title;
  document.body.replaceWith(document.adoptNode(doc.body));
  // Scripts parsed by DOMParser do not run: load the page's own module again (common.js is already loaded).
  for (const old of document.body.querySelectorAll("script[src]")) {
    const script = document.createElement("script");
    script.type = "module";
    script.src = old.src.includes("common.js") ? old.src + "?page" : old.src;
    old.replaceWith(script);
  }
}

document.addEventListener("scalescope:key", load);
load();
