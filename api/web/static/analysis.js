// Analysis page: while the analysis runs, follow stage and progress; once done, load the page with the report.
import { apiJson } from "./common.js";

const root = document.getElementById("analysis");
const id = root.dataset.analysisId;

async function poll() {
  if (!["queued", "running"].includes(root.dataset.status)) return;
  try {
    const a = await apiJson(`/api/v1/analyses/${id}`);
    if (a.status === "done" || a.status === "failed") {
      location.reload();
      return;
    }
    document.getElementById("analysis-status").textContent = a.status;
    document.getElementById("analysis-stage").textContent = a.stage || "waiting for a worker";
    document.getElementById("analysis-progress").value = a.progress;
    document.getElementById("analysis-pct").textContent = `${Math.round(100 * a.progress)}%`;
  } catch (error) {
    console.warn("progress:", error.message);
  }
  setTimeout(poll, 1500);
}

const select = document.getElementById("compare-select");
if (select) select.addEventListener("change", () => { if (select.value) select.form.requestSubmit(); });
poll();
