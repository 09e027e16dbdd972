// Analyses page: sort by a column (click its heading; again to reverse), filter by text, status and dataset,
// and pick up to data-max-compare finished analyses for the comparison page.
const table = document.getElementById("runs");
const body = table.tBodies[0];
const rows = [...body.querySelectorAll("tr[data-analysis-id]")];
const maxCompare = Number(table.dataset.maxCompare) || 8;
const text = document.getElementById("runs-text");
const status = document.getElementById("runs-status");
const dataset = document.getElementById("runs-dataset");
const compare = document.getElementById("runs-compare");
const message = document.getElementById("runs-message");

function cellValue(row, index, kind) {
  const cell = row.cells[index];
  const raw = cell.dataset.value !== undefined ? cell.dataset.value : cell.textContent.trim();
  if (kind !== "num") return raw.toLowerCase();
  return raw === "" ? null : Number(raw);
}

let sorted = { index: -1, dir: 1 };
for (const [index, th] of [...table.tHead.rows[0].cells].entries()) {
  if (!th.dataset.sort) continue;
  th.classList.add("sortable");
  th.tabIndex = 0;
  const sort = () => {
    const dir = sorted.index === index ? -sorted.dir : (th.dataset.sort === "num" ? -1 : 1);
    sorted = { index, dir };
    const kind = th.dataset.sort;
    const keyed = rows.map((row) => [cellValue(row, index, kind), row]);
    keyed.sort((a, b) => {
      if (a[0] === b[0]) return 0;
      if (a[0] === null) return 1;  // empty cells last, whichever the direction
      if (b[0] === null) return -1;
      return (a[0] < b[0] ? -1 : 1) * dir;
    });
    body.append(...keyed.map(([, row]) => row));
    for (const other of table.tHead.rows[0].cells) other.removeAttribute("aria-sort");
    th.setAttribute("aria-sort", dir > 0 ? "ascending" : "descending");
  };
  th.addEventListener("click", sort);
  th.addEventListener("keydown", (event) => { if (event.key === "Enter") sort(); });
}

function filter() {
  const words = text.value.toLowerCase().split(/\s+/).filter(Boolean);
  let shown = 0;
  for (const row of rows) {
    const hay = row.textContent.toLowerCase();
    const ok = words.every((w) => hay.includes(w)) && (!status.value || row.dataset.status === status.value)
      && (!dataset.value || row.dataset.dataset === dataset.value);
    row.hidden = !ok;
    if (ok) shown++;
  }
  document.getElementById("runs-count").textContent = `${shown} of ${rows.length} analyses`;
}
text.addEventListener("input", filter);
status.addEventListener("change", filter);
dataset.addEventListener("change", filter);

function picked() {
  return [...body.querySelectorAll("input.pick:checked")].map((box) => box.value);
}
body.addEventListener("change", (event) => {
  if (!event.target.classList.contains("pick")) return;
  const ids = picked();
  if (ids.length > maxCompare) {
    event.target.checked = false;
    message.textContent = `at most ${maxCompare} analyses at a time`;
    message.className = "message error";
  } else {
    message.textContent = ids.length ? `${ids.length} selected` : "";
    message.className = "message";
  }
  compare.disabled = picked().length === 0;
});
compare.addEventListener("click", () => {
  const ids = picked();
  if (ids.length) location.href = `/analyses/compare?ids=${ids.join(",")}`;
});
filter();
