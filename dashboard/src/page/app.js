// The fleet page: renders each view the server sends on /events. Data
// goes into the page as text only (textContent), never as markup.
"use strict";

let latest = null;

function el(tag, attributes, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attributes || {})) {
    if (value !== null && value !== undefined) node.setAttribute(name, value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

function pad(n) { return String(n).padStart(2, "0"); }

// ISO 8601 in the browser's time zone: 2026-12-18 14:35:02.
function localTime(ms) {
  if (!ms) return "—";
  const d = new Date(ms);
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ` +
    `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

function version(v) { return v ? `${v.name}@${v.version}` : "—"; }

// "HealthCheckFailed" -> "health check failed".
function words(name) {
  return String(name).replace(/([a-z])([A-Z])/g, "$1 $2").toLowerCase();
}

function strategy(s) {
  if (s === "Single") return "one cell";
  if (s === "List") return "every cell at once";
  if (typeof s === "string") return words(s);
  if (s.Canary) return `canary ${s.Canary.canary} first`;
  if (s.CanaryPlaybacks) {
    return `canary ${s.CanaryPlaybacks.canary} first, the rest after ${s.CanaryPlaybacks.successes} successful playbacks`;
  }
  return words(Object.keys(s)[0]);
}

function fill(id, rows) {
  const body = document.querySelector(`#${id} tbody`);
  body.replaceChildren(...rows);
  document.getElementById(`${id}-empty`).hidden = rows.length > 0;
}

function lastPlayback(p) {
  if (!p) return el("span", { class: "muted" }, "none yet");
  const outcome = p.reached_goal
    ? el("span", { class: "good" }, "reached the goal")
    : el("span", { class: "bad" }, `stopped short: ${p.stop_kind}`);
  const error = p.true_error_mm === null ? "" : `, ${p.true_error_mm.toFixed(2)} mm from the goal`;
  return el("span", {}, outcome,
    ` (${version(p.model)}, ${p.steps} steps, ${(p.duration_ms / 1000).toFixed(1)} s${error}${p.corrected ? ", corrected" : ""}) at ${localTime(p.started_unix_ms)}`);
}

function renderCells(view) {
  fill("cells", view.cells.map((c) => el("tr", { "data-cell": c.cell },
    el("td", {}, c.cell),
    el("td", { class: c.online ? "online" : "offline" }, c.online ? "online" : "offline"),
    el("td", { class: "running" }, version(c.running)),
    el("td", {}, c.active_rollout === null ? "—" : `rollout ${c.active_rollout}`),
    el("td", {}, lastPlayback(c.last_playback)),
    el("td", {}, c.field.length ? null : el("span", { class: "muted" }, "—"), ...c.field.map((f) => el("div", {},
      `${version(f.model)}: ${f.reached_goal} of ${f.playbacks} reached the goal (${Math.round(100 * f.success_rate)} %)`
      + (f.corrected ? `, ${f.corrected} corrected` : "")))),
  )));
}

function renderRollouts(view) {
  const box = document.getElementById("rollouts");
  box.replaceChildren(...view.rollouts.map((r) => el("div", { class: "rollout", "data-rollout": r.id },
    el("h3", {}, `${words(r.kind)} ${r.id}: ${r.target ? version(r.target) : "each cell to its previous version"} — ${words(r.state)}`),
    el("div", { class: "muted" },
      `${strategy(r.strategy)}; asked by ${r.requested_by} at ${localTime(r.created_unix_ms)}`
      + (r.finished_unix_ms ? `; finished ${localTime(r.finished_unix_ms)}` : "")
      + (r.reason ? `; ${r.reason}` : "")),
    el("table", {}, el("tbody", {}, ...r.cells.map((c) => el("tr", { "data-cell": c.cell },
      el("td", {}, c.cell),
      el("td", {}, version(c.target)),
      el("td", { class: "state" }, words(c.state)),
      el("td", {}, c.reason || ""),
      el("td", { class: "muted" }, localTime(c.updated_unix_ms)))))),
  )));
  document.getElementById("rollouts-empty").hidden = view.rollouts.length > 0;
}

function jobProgress(j) {
  const p = j.progress;
  if (!p || j.state !== "Running") return words(j.phase || j.state);
  const details = [];
  if (p.epoch) details.push(`epoch ${p.epoch}`);
  if (p.residual !== null && p.residual !== undefined) details.push(`residual ${p.residual.toPrecision(3)}`);
  if (p.eta_seconds !== null && p.eta_seconds !== undefined) details.push(`at most ${Math.ceil(p.eta_seconds)} s left`);
  return el("span", {}, el("progress", { max: "1", value: String(p.fraction) }),
    ` ${j.phase}${details.length ? " (" + details.join(", ") + ")" : ""}`);
}

function renderJobs(view) {
  fill("jobs", view.jobs.map((j) => el("tr", { "data-job": j.id },
    el("td", {}, j.id),
    el("td", {}, j.spec.cell),
    el("td", {}, j.spec.task),
    el("td", {}, words(j.state) + (j.error ? `: ${j.error}` : "")),
    el("td", {}, jobProgress(j)),
    el("td", {}, j.submitted_by),
    el("td", {}, publication(j.publication)),
  )));
}

function publication(p) {
  if (!p) return "—";
  if (p.Registered) return `registered as ${version(p.Registered)}`;
  if (p.Pending) return `pending (${p.Pending.attempts} attempts${p.Pending.last_error ? ": " + p.Pending.last_error : ""})`;
  if (p.Refused) return `refused: ${p.Refused.reason}`;
  return words(Object.keys(p)[0]);
}

const ARRIVAL = {
  Complete: "yes",
  Arriving: "no: arriving",
  CellOffline: "no: its cell is offline; the rest comes when it is back",
  Interrupted: "no: interrupted (kept, not trained on)",
};

function renderDemonstrations(view) {
  fill("demonstrations", view.demonstrations.map((e) => el("tr", { "data-cell": e.cell },
    el("td", {}, e.cell),
    el("td", {}, e.episode + (e.corrects ? ` (a correction of ${e.corrects})` : "")),
    el("td", {}, e.task || "?"),
    el("td", {}, e.operator || "?"),
    el("td", {}, localTime(e.started_unix_ms)),
    el("td", {}, e.steps),
    el("td", {}, e.duration_ms === null ? "—" : `${(e.duration_ms / 1000).toFixed(1)} s`),
    el("td", {}, ARRIVAL[e.arrival] || words(e.arrival)),
  )));
}

function renderHistory(view) {
  const select = document.getElementById("history-cell");
  const chosen = select.value;
  const cells = [...new Set(view.history.map((h) => h.cell).concat(view.cells.map((c) => c.cell)))].sort();
  select.replaceChildren(el("option", { value: "" }, "every cell"),
    ...cells.map((c) => el("option", { value: c }, c)));
  select.value = cells.includes(chosen) ? chosen : "";
  const span = Number(document.getElementById("history-since").value || 0);
  const since = span ? Date.now() - span : 0;
  fill("history", view.history
    .filter((h) => !select.value || h.cell === select.value)
    .filter((h) => h.since_unix_ms >= since)
    .map((h) => el("tr", { "data-cell": h.cell },
      el("td", {}, localTime(h.since_unix_ms)),
      el("td", {}, h.cell),
      el("td", {}, version(h.model)),
      el("td", {}, h.ordered_by),
      el("td", {}, words(h.state)),
      el("td", {}, h.requested_by),
      el("td", {}, h.reason || ""),
    )));
}

function renderModels(view) {
  fill("models", view.models.map((m) => el("tr", {},
    el("td", {}, m.name),
    el("td", {}, m.task),
    el("td", {}, `${m.name}@${m.latest_version}`),
    el("td", {}, localTime(m.created_unix_ms)),
    el("td", {}, m.created_by),
  )));
}

function source(name, state) {
  if (state.answered) return el("span", { class: "good" }, `${name} answers`);
  const since = state.last_answer_unix_ms ? `; shown as of ${localTime(state.last_answer_unix_ms)}` : "";
  return el("span", { class: "bad", title: state.problem || "" }, `${name} does not answer${since}`);
}

function render(view) {
  latest = view;
  document.getElementById("sources").replaceChildren(
    source("registry", view.registry), source("trainer", view.trainer));
  document.getElementById("updated").textContent = `as of ${localTime(view.taken_unix_ms)}`;
  renderCells(view);
  renderRollouts(view);
  renderJobs(view);
  renderDemonstrations(view);
  renderHistory(view);
  renderModels(view);
  document.body.dataset.views = String(Number(document.body.dataset.views || 0) + 1);
}

function connect() {
  const link = document.getElementById("link");
  const events = new EventSource("/events");
  events.addEventListener("open", () => {
    link.className = "badge live";
    link.textContent = "live";
  });
  events.addEventListener("fleet", (event) => render(JSON.parse(event.data)));
  events.addEventListener("error", () => {
    // The browser reconnects by itself; say so meanwhile.
    link.className = "badge lost";
    link.textContent = "reconnecting…";
  });
}

for (const id of ["history-cell", "history-since"]) {
  document.getElementById(id).addEventListener("change", () => {
    if (latest) renderHistory(latest);
  });
}
connect();
