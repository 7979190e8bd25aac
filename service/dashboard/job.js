// Brass dashboard: one job's page (image, formats, stats, frames, the actions).

import {
  FINISHED, Unauthorized, api, blobURL, el, failure, getJSON, hooks, labelsOf, progressBar, route, say, seconds, view, when,
} from "./core.js";

const FORMATS = ["png", "exr", "tiff", "jpg"];
let framesMissing = false; // the server has no GET /v1/jobs/{id}/frames

// --- one job's page

async function act(label, path, options) {
  try {
    const r = await api(path, options);
    if (r.status === 404 || r.status === 405) {
      const job = await api(`v1/jobs/${route().id}`);
      if (job.ok) throw new Error(`${label} is not available on this server (${r.status})`);
    }
    if (!r.ok) throw await failure(r);
    say(`${label}: done`);
  } catch (error) {
    if (!(error instanceof Unauthorized)) say(`${label}: ${error.message}`, true);
  }
  hooks.refresh();
}

function jobActions(job) {
  const open = !FINISHED.has(job.status);
  const typing = document.activeElement && document.activeElement.id === "priority-input";
  const value = typing ? document.activeElement.value : String(job.priority);
  const priority = el("input", { id: "priority-input", type: "number", step: "1", value });
  return el(
    "div",
    { class: "actions" },
    el("button", {
      id: "cancel",
      type: "button",
      disabled: !open,
      text: "Cancel",
      onclick: () => act("Cancel", job.links.self, { method: "DELETE" }),
    }),
    el("button", {
      id: "retry",
      type: "button",
      disabled: !(job.status === "failed" || job.status === "cancelled"),
      text: "Retry",
      onclick: () => act("Retry", `${job.links.self}/retry`, { method: "POST" }),
    }),
    el("label", {}, "Priority ", priority),
    el("button", {
      id: "set-priority",
      type: "button",
      disabled: !open,
      text: "Set priority",
      onclick: () => {
        const n = Number.parseInt(priority.value, 10);
        if (Number.isNaN(n)) return say("Priority: type a whole number", true);
        act("Priority", job.links.self, { method: "PATCH", body: { priority: n } });
      },
    }),
  );
}

function statText(value) {
  if (typeof value === "number" && !Number.isInteger(value)) return value.toPrecision(4);
  if (Array.isArray(value) && value.length === 0) return "—";
  if (value !== null && typeof value === "object") return JSON.stringify(value);
  return String(value);
}

// stats.error (docs/service.md, "Error estimate") as the CLI prints it
function errorText(error) {
  if (error.unavailable) return `unavailable (${error.unavailable})`;
  const e = error.reference ? error.fp32 : error;
  if (!e) return "fp64: the reference itself";
  const pct = (x) => `${(100 * x).toFixed(2)} %`;
  return `${pct(e.bad_share)} of pixels beyond 2/255 of fp64 (95 % bound ` +
    `${pct(e.bad_share_upper95)}), max ${e.max_diff.toFixed(4)}, ${e.sample} pixels sampled` +
    (error.reference ? "; then rendered in fp64" : "");
}

function statsTable(job) {
  const rows = [
    ["status", job.status],
    ["priority", job.priority],
    ["attempts", job.attempts],
    ["submitted", when(job.created_at)],
    ["started", when(job.started_at)],
    ["finished", when(job.finished_at)],
    ["took", seconds(job.started_at, job.finished_at)],
  ];
  if (job.name) rows.splice(0, 0, ["name", job.name]);
  if (labelsOf(job).length) rows.push(["labels", labelsOf(job).join(", ")]);
  for (const [key, value] of Object.entries(job.stats || {})) {
    rows.push([key, key === "error" && value ? errorText(value) : statText(value)]);
  }
  return el(
    "table",
    { id: "job-stats", class: "kv" },
    el("tbody", {}, rows.map(([k, v]) => el("tr", { "data-key": k }, el("th", { text: k }), el("td", { text: v })))),
  );
}

async function download(job, format) {
  try {
    const url = await blobURL(`${job.links.image}?format=${format}`);
    const a = el("a", { href: url, download: `${job.id}.${format}` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
  } catch (error) {
    if (!(error instanceof Unauthorized)) say(`Download ${format}: ${error.message}`, true);
  }
}

async function preview(job) {
  const box = el("div", { id: "preview" });
  if (job.status === "succeeded") {
    const img = el("img", { id: "job-image", alt: `the image of job ${job.id}` });
    const keep = document.getElementById("job-image");
    if (keep && keep.dataset.job === job.id) return keep.parentNode;
    img.dataset.job = job.id;
    try {
      img.src = await blobURL(`${job.links.image}?format=png`);
    } catch (error) {
      if (error instanceof Unauthorized) throw error;
      return el("div", { id: "preview" }, el("p", { class: "error", text: `No image: ${error.message}` }));
    }
    box.append(img);
    box.append(
      el("div", { class: "formats" }, "Download: ", FORMATS.map((f) =>
        el("button", { type: "button", class: "format", "data-format": f, text: f.toUpperCase(), onclick: () => download(job, f) }),
      )),
    );
  } else if (job.status === "running" || job.status === "queued") {
    box.append(el("p", { class: "rendering", text: `${job.status}: ${Math.round(job.progress * 100)}% of its tiles done` }));
    if (job.links.preview) {
      try {
        box.append(el("img", { id: "job-preview", alt: "partial image", src: await blobURL(job.links.preview) }));
      } catch (_) {
        // no partial image yet
      }
    }
  }
  return box;
}

async function framesTable(job) {
  if (framesMissing) return null;
  const r = await api(job.links.frames || `${job.links.self}/frames`);
  if (r.status === 404 || r.status === 405) {
    // a missing route, not a missing job: stop asking
    framesMissing = r.status === 405 || !(await r.text()).includes("job-not-found");
    return null;
  }
  if (!r.ok) return null;
  const { frames } = await r.json();
  if (!frames || (frames.length === 1 && frames[0].frame === null)) return null;
  return el(
    "table",
    { id: "frames" },
    el("thead", {}, el("tr", {}, ["Frame", "Status", "Progress", "Attempts", "Error"].map((t) => el("th", { text: t })))),
    el("tbody", {}, frames.map((f) =>
      el("tr", { "data-frame": f.frame },
        el("td", { class: "num", text: f.frame }),
        el("td", {}, el("span", { class: `status status-${f.status}`, text: f.status })),
        el("td", {}, progressBar(f.progress)),
        el("td", { class: "num", text: f.attempts }),
        el("td", { text: f.error || "" }),
      ),
    )),
  );
}

export async function showJob(id) {
  let job;
  try {
    job = await getJSON(`v1/jobs/${id}`);
  } catch (error) {
    if (error.status === 404) {
      view.replaceChildren(el("p", { class: "error", text: `No job ${id} on this server.` }));
      return;
    }
    throw error;
  }
  const [image, frames] = await Promise.all([preview(job), framesTable(job)]);
  if (route().id !== id) return;
  view.replaceChildren(
    el(
      "section",
      { id: "job", "data-job-id": job.id, "data-status": job.status },
      el("h2", {}, job.name || `Job ${job.id}`, " ", el("span", { id: "job-status", class: `status status-${job.status}`, text: job.status })),
      progressBar(job.progress),
      jobActions(job),
      el("div", { class: "columns" }, image, statsTable(job)),
      job.error ? el("div", {}, el("h3", { text: "Error" }), el("pre", { id: "job-error", class: "error", text: job.error })) : null,
      frames ? el("div", {}, el("h3", { text: "Frames" }), frames) : null,
    ),
  );
}
