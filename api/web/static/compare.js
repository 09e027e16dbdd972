// Comparison page: the saliency curves of every analysis, one panel per descriptor, on a shared x axis (the
// scales' relative position, or their own values: HKS time / WKS energy at a typical shape), drawn as SVG.
const doc = JSON.parse(document.getElementById("compare-data").textContent);
const charts = document.getElementById("compare-charts");
const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];
const SVG = "http://www.w3.org/2000/svg";
const W = 460, H = 280, M = { left: 56, right: 12, top: 14, bottom: 42 };

function svg(tag, attrs = {}, text = null) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== null) node.textContent = text;
  return node;
}

function ticks(lo, hi, n = 5) {
  const span = hi - lo || 1;
  const step = 10 ** Math.floor(Math.log10(span / n));
  const nice = [1, 2, 5, 10].map((m) => m * step).find((s) => span / s <= n) || step * 10;
  const out = [];
  for (let t = Math.ceil(lo / nice) * nice; t <= hi + 1e-12; t += nice) out.push(Math.abs(t) < 1e-12 ? 0 : t);
  return out;
}

function fmt(x) {
  return Math.abs(x) >= 100 || x === 0 ? x.toFixed(0) : Number(x.toPrecision(3)).toString();
}

function panel(kind, series, axisLabel) {
  const xs = series.flatMap((s) => s.x), ys = series.flatMap((s) => s.y).concat([0]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  const pad = (y1 - y0) * 0.06 || 0.01;
  const sx = (x) => M.left + ((x - x0) / (x1 - x0 || 1)) * (W - M.left - M.right);
  const sy = (y) => H - M.bottom - ((y - (y0 - pad)) / (y1 - y0 + 2 * pad)) * (H - M.top - M.bottom);
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img",
    "aria-label": `${kind} saliency of ${series.length} analyses`, class: "compare-chart", "data-kind": kind });
  for (const t of ticks(y0 - pad, y1 + pad)) {
    root.append(svg("line", { x1: M.left, x2: W - M.right, y1: sy(t), y2: sy(t), stroke: t === 0 ? "#555" : "#e3e6ea" }));
    root.append(svg("text", { x: M.left - 6, y: sy(t) + 4, "text-anchor": "end", "font-size": 11 }, fmt(t)));
  }
  for (const t of ticks(x0, x1)) {
    root.append(svg("line", { x1: sx(t), x2: sx(t), y1: H - M.bottom, y2: H - M.bottom + 4, stroke: "#555" }));
    root.append(svg("text", { x: sx(t), y: H - M.bottom + 16, "text-anchor": "middle", "font-size": 11 }, fmt(t)));
  }
  root.append(svg("text", { x: (M.left + W - M.right) / 2, y: H - 8, "text-anchor": "middle", "font-size": 12 }, axisLabel));
  root.append(svg("text", { x: 14, y: (M.top + H - M.bottom) / 2, "text-anchor": "middle", "font-size": 12,
    transform: `rotate(-90 14 ${(M.top + H - M.bottom) / 2})` }, "saliency s_i (mAP drop)"));
  for (const s of series) {
    const points = s.x.map((x, i) => `${sx(x).toFixed(1)},${sy(s.y[i]).toFixed(1)}`).join(" ");
    const line = svg("polyline", { points, fill: "none", stroke: s.colour, "stroke-width": 1.8, class: "curve",
      "data-analysis-id": s.id });
    line.append(svg("title", {}, `#${s.id} (${s.label})`));
    root.append(line);
  }
  return root;
}

function draw() {
  const mode = document.querySelector("input[name=axis]:checked").value;
  const kinds = [...new Set(doc.runs.flatMap((r) => Object.keys(r.saliency)))];
  charts.replaceChildren();
  for (const kind of kinds) {
    const series = [];
    let label = "relative position of the scale";
    let fallback = false;
    doc.runs.forEach((run, k) => {
      const curve = run.saliency[kind];
      if (!curve) return;
      const n = curve.values.length;
      let x = curve.values.map((_, i) => (n > 1 ? i / (n - 1) : 0));
      if (mode === "values") {
        if (curve.scale) { x = curve.scale.values; label = curve.scale.label; } else fallback = true;
      }
      series.push({ id: run.id, label: `${run.dataset}, K=${run.K}, T=${run.T}`, x, y: curve.values,
        colour: COLOURS[k % COLOURS.length] });
    });
    if (!series.length) continue;
    if (fallback && mode === "values") label += " (some analyses: relative position, no spectra to place them)";
    const figure = document.createElement("figure");
    figure.append(panel(kind, series, label));
    const caption = document.createElement("figcaption");
    caption.textContent = `${kind}: ` + series.map((s) => `#${s.id} ${s.label}`).join(" · ");
    figure.append(caption);
    charts.append(figure);
  }
  const legend = document.createElement("p");
  legend.className = "legend";
  doc.runs.forEach((run, k) => {
    const item = document.createElement("span");
    item.className = "legend-item";
    const swatch = document.createElement("span");
    swatch.className = `swatch swatch-${k}`;
    item.append(swatch, document.createTextNode(` #${run.id} ${run.dataset} (K=${run.K}, T=${run.T}) `));
    legend.append(item);
  });
  charts.append(legend);
  charts.dataset.mode = mode;
}

for (const radio of document.querySelectorAll("input[name=axis]")) radio.addEventListener("change", draw);
document.getElementById("compare-only-differences").addEventListener("change", (event) => {
  for (const row of document.querySelectorAll("#compare-verdicts tr[data-claim]")) {
    row.hidden = event.target.checked && !row.classList.contains("differs");
  }
});
draw();
