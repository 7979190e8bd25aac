// Brass dashboard: the jobs table (thumbnails, filters, sorting) and the queue panel.

import {
  api, blobURL, el, framesText, getJSON, hooks, labelsOf, pictureURL, progressBar, route, seconds, view, when,
} from "./core.js";

const MAX_THUMBS = 200; // blob URLs kept for thumbnails
const thumbs = new Map(); // job id -> blob URL, or null once the image is gone
const state = { status: "", text: "", sort: "created_at", dir: -1 };

// --- thumbnails (fetched with the token, shown as blob: URLs)

function thumbnail(job) {
  const img = el("img", { class: "thumb", alt: `job ${job.id.slice(0, 8)}`, "data-thumb": job.id });
  if (job.status !== "succeeded") return el("span", { class: "no-thumb", text: "—" });
  if (thumbs.has(job.id)) {
    const url = thumbs.get(job.id);
    if (url === null) return el("span", { class: "no-thumb", text: "—", title: "no image to show" });
    img.src = url;
    return img;
  }
  thumbs.set(job.id, undefined);
  blobURL(pictureURL(job))
    .then((url) => {
      thumbs.set(job.id, url);
      for (const node of document.querySelectorAll(`img[data-thumb="${job.id}"]`)) node.src = url;
      while (thumbs.size > MAX_THUMBS) {
        const [oldest, old] = thumbs.entries().next().value;
        if (old) URL.revokeObjectURL(old);
        thumbs.delete(oldest);
      }
    })
    .catch(() => thumbs.set(job.id, null));
  return img;
}

// --- the jobs table

const COLUMNS = [
  ["thumb", "Image", null],
  ["id", "Job", (j) => j.name || j.id],
  ["status", "Status", (j) => j.status],
  ["progress", "Progress", (j) => j.progress],
  ["priority", "Priority", (j) => j.priority],
  ["frames", "Frames", (j) => framesText(j)],
  ["attempts", "Attempts", (j) => j.attempts],
  ["created_at", "Submitted", (j) => j.created_at],
  ["duration", "Took", (j) => (j.started_at ? new Date(j.finished_at || Date.now()) - new Date(j.started_at) : -1)],
];

function sortJobs(jobs) {
  const column = COLUMNS.find((c) => c[0] === state.sort);
  if (!column || !column[2]) return jobs;
  const key = column[2];
  return [...jobs].sort((a, b) => {
    const x = key(a);
    const y = key(b);
    return (x < y ? -1 : x > y ? 1 : 0) * state.dir;
  });
}

function matches(job) {
  const text = state.text.toLowerCase();
  if (!text) return true;
  const hay = [job.id, job.name || "", job.status, ...labelsOf(job)].join(" ").toLowerCase();
  return hay.includes(text);
}

function jobRow(job) {
  return el(
    "tr",
    { "data-job-id": job.id, "data-status": job.status },
    el("td", {}, thumbnail(job)),
    el(
      "td",
      { class: "job" },
      el("a", { href: `#/jobs/${job.id}`, class: "job-link", text: job.name || job.id.slice(0, 12) }),
      el("div", { class: "labels" }, labelsOf(job).map((l) => el("span", { class: "label", text: l }))),
    ),
    el("td", {}, el("span", { class: `status status-${job.status}`, text: job.status })),
    el("td", {}, progressBar(job.progress)),
    el("td", { class: "num", text: job.priority }),
    el("td", { class: "num", text: framesText(job) }),
    el("td", { class: "num", text: job.attempts }),
    el("td", { text: when(job.created_at) }),
    el("td", { class: "num", text: seconds(job.started_at, job.finished_at) }),
  );
}

function jobsControls() {
  const status = el(
    "select",
    {
      id: "status-filter",
      onchange: (e) => {
        state.status = e.target.value;
        hooks.refresh();
      },
    },
    el("option", { value: "", text: "every status" }),
    ["queued", "running", "succeeded", "failed", "cancelled"].map((s) =>
      el("option", { value: s, text: s, selected: state.status === s }),
    ),
  );
  const text = el("input", {
    id: "text-filter",
    type: "search",
    placeholder: "filter: id, name, label",
    value: state.text,
    oninput: (e) => {
      state.text = e.target.value;
      hooks.refreshSoon();
    },
  });
  return el("div", { class: "controls" }, el("label", {}, "Show ", status), text);
}

function header() {
  return el(
    "tr",
    {},
    COLUMNS.map(([key, title, sortable]) => {
      const mark = state.sort === key ? (state.dir > 0 ? " ▲" : " ▼") : "";
      if (!sortable) return el("th", { text: title });
      return el("th", {
        class: "sortable",
        "data-sort": key,
        text: title + mark,
        onclick: () => {
          state.dir = state.sort === key ? -state.dir : -1;
          state.sort = key;
          hooks.refresh();
        },
      });
    }),
  );
}

export async function showJobs() {
  const query = new URLSearchParams({ limit: "100" });
  if (state.status) query.set("status", state.status);
  const [list, queue] = await Promise.all([getJSON(`v1/jobs?${query}`), queueStats()]);
  if (route().page !== "jobs") return;
  const jobs = sortJobs(list.jobs.filter(matches));
  let controls = document.getElementById("jobs-controls");
  if (!controls) {
    controls = el("div", { id: "jobs-controls" }, jobsControls());
    view.replaceChildren(el("section", { id: "queue" }), controls, el("table", { id: "jobs" }));
  }
  showQueue(queue);
  const table = document.getElementById("jobs");
  const body = jobs.length
    ? jobs.map(jobRow)
    : [el("tr", {}, el("td", { colspan: String(COLUMNS.length), class: "empty", text: "no jobs" }))];
  table.replaceChildren(el("thead", {}, header()), el("tbody", {}, body));
}

// --- the queue panel

async function queueStats() {
  const r = await api("v1/stats/queue");
  return r.ok ? r.json() : null;
}

function showQueue(stats) {
  const panel = document.getElementById("queue");
  if (!stats) {
    panel.replaceChildren(el("p", { text: "This server has no queue statistics." }));
    return;
  }
  const done = stats.finished.map((m) => m.succeeded + m.failed + m.cancelled);
  const total = done.reduce((a, b) => a + b, 0);
  const canvas = el("canvas", { id: "throughput", width: "360", height: "48" });
  panel.replaceChildren(
    el(
      "dl",
      { class: "numbers" },
      el("dt", { text: "Queued" }),
      el("dd", { id: "queue-depth", text: stats.depth }),
      el("dt", { text: "Running" }),
      el("dd", { id: "queue-running", text: stats.running }),
      el("dt", { text: `Finished, last ${stats.window_minutes} min` }),
      el("dd", { id: "queue-finished", text: total }),
      el("dt", { text: "Per minute" }),
      el("dd", { text: (total / stats.window_minutes).toFixed(2) }),
    ),
    el("figure", {}, canvas, el("figcaption", { text: "jobs finished per minute, last hour (red: failed)" })),
  );
  drawBars(canvas, stats.finished);
}

function drawBars(canvas, minutes) {
  const ctx = canvas.getContext("2d");
  const peak = Math.max(1, ...minutes.map((m) => m.succeeded + m.failed + m.cancelled));
  const w = canvas.width / minutes.length;
  minutes.forEach((m, i) => {
    let y = canvas.height;
    for (const [n, colour] of [[m.succeeded, "#3b7d3b"], [m.cancelled, "#888"], [m.failed, "#b33"]]) {
      const h = (n / peak) * (canvas.height - 2);
      ctx.fillStyle = colour;
      ctx.fillRect(i * w, y - h, Math.max(1, w - 1), h);
      y -= h;
    }
  });
}
