import { apiJson, say } from "./common.js";

const form = document.getElementById("create-dataset");
form.addEventListener("submit", async (event) => {
  event.preventDefault();
  const name = document.getElementById("dataset-name").value.trim();
  say("create-message", "creating…");
  try {
    const dataset = await apiJson("/api/v1/datasets", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ name }),
    });
    location.assign(`/datasets/${dataset.id}`);
  } catch (error) {
    say("create-message", error.message, "error");
  }
});
