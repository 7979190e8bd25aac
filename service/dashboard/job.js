// Brass dashboard: one job's page (image, formats, stats, frames, the actions).

import {
  FINISHED, Unauthorized, api, blobURL, el, failure, getJSON, hooks, labelsOf, pictureURL, previewURL,
  progressBar, redraw, route, say, seconds, view, when,
} from "./core.js";

const FORMATS = ["png", "exr", "tiff", "jpg"];
// A many-frame job's image is every frame: an archive of one format, or a video.
const SEQUENCES = [["png", "zip"], ["exr", "zip"], ["mp4", "mp4"], ["webm", "webm"]];
const PREVIEW_MS = 1000; // the live preview's refresh while a job renders
let framesMissing = false; // the server has no GET /v1/jobs/{id}/frames
// The newest live preview: its blob URL is kept (and shown at once on a redraw)
// until a newer one replaces it.
const live = { job: null, url: null, rows: "", frame: null, busy: false, ticking: null };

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
  const priority = el("input", { id: "priority-input", type: "number", step: "1", value: String(job.priority) });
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
        // by id: a redraw keeps the field being typed in, not this closure's copy
        const n = Number.parseInt(document.getElementById("priority-input").value, 10);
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

async function download(job, format, extension = format) {
  try {
    const url = await blobURL(`${job.links.image}?format=${format}`);
    const a = el("a", { href: url, download: `${job.id}.${extension}` });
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
      img.src = await blobURL(pictureURL(job));
    } catch (error) {
      if (error instanceof Unauthorized) throw error;
      return el("div", { id: "preview" }, el("p", { class: "error", text: `No image: ${error.message}` }));
    }
    box.append(img);
    const choices = job.frames ? SEQUENCES : FORMATS.map((f) => [f, f]);
    box.append(
      el("div", { class: "formats" }, "Download: ", choices.map(([f, ext]) =>
        el("button", {
          type: "button", class: "format", "data-format": f,
          text: job.frames && ext === "zip" ? `${f.toUpperCase()} frames (zip)` : f.toUpperCase(),
          onclick: () => download(job, f, ext),
        }),
      )),
    );
  } else if (job.status === "running" || job.status === "queued") {
    box.append(el("p", { class: "rendering", text: `${job.status}: ${Math.round(job.progress * 100)}% of its tiles done` }));
    const shown = live.job === job.id ? live.url : null;
    box.append(
      el("img", { id: "job-preview", alt: "the image so far", src: shown }),
      el("p", { id: "preview-rows", class: "hint", text: shown ? rowsText() : "waiting for the first tile" }),
    );
  }
  return box;
}

// --- the live preview: the finished tiles of the frame rendering now

function rowsText() {
  const [done, total] = live.rows.split("/").map(Number);
  const frame = live.frame === null ? "" : `frame ${live.frame}: `;
  if (!total) return `${frame}waiting for the first tile`;
  return `${frame}${done} of ${total} preview rows rendered`;
}

async function fetchPreview(job) {
  if (live.busy) return;
  live.busy = true;
  try {
    const r = await api(previewURL(job));
    if (!r.ok) return;
    const url = URL.createObjectURL(await r.blob());
    const old = live.url;
    Object.assign(live, {
      job: job.id, url, rows: r.headers.get("Brass-Preview-Rows") || "", frame: r.headers.get("Brass-Preview-Frame"),
    });
    const img = document.getElementById("job-preview");
    if (img) img.src = url;
    const note = document.getElementById("preview-rows");
    if (note) note.textContent = rowsText();
    if (old) URL.revokeObjectURL(old);
  } catch (_) {
    // the next tick tries again (a 401 has asked for the token already)
  } finally {
    live.busy = false;
  }
}

// Refresh the preview every PREVIEW_MS while this job's page is open and the job
// renders; a finished job shows its image instead.
function keepPreviewing(job) {
  if (FINISHED.has(job.status)) {
    if (live.ticking === job.id) live.ticking = null;
    if (live.job === job.id && live.url) URL.revokeObjectURL(live.url);
    if (live.job === job.id) Object.assign(live, { job: null, url: null });
    return;
  }
  if (live.ticking === job.id) return;
  live.ticking = job.id;
  const tick = async () => {
    if (route().id !== job.id || live.ticking !== job.id) {
      if (live.ticking === job.id) live.ticking = null;
      return;
    }
    await fetchPreview(job);
    setTimeout(tick, PREVIEW_MS);
  };
  tick();
}

// The frames of a many-frame job (null for a still, or where the server has no list).
async function loadFrames(job) {
  if (framesMissing) return null;
  const r = await api(`${job.links.self}/frames`);
  if (r.status === 404 || r.status === 405) {
    // a missing route, not a missing job: stop asking
    framesMissing = r.status === 405 || !(await r.text()).includes("job-not-found");
    return null;
  }
  if (!r.ok) return null;
  const { frames } = await r.json();
  return !frames || (frames.length === 1 && frames[0].frame === null) ? null : frames;
}

function framesTable(frames) {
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

// What the page shows now: it is redrawn only when the job or its frames changed
// (an event of another job leaves it alone: no flicker, no button swapped under the
// pointer).
let drawn = { id: null, what: null };

export async function showJob(id) {
  let job;
  try {
    job = await getJSON(`v1/jobs/${id}`);
  } catch (error) {
    if (error.status === 404) {
      view.replaceChildren(el("p", { class: "error", text: `No job ${id} on this server.` }));
      drawn = { id: null, what: null };
      return;
    }
    throw error;
  }
  const frames = await loadFrames(job);
  const what = JSON.stringify([job, frames]);
  const current = document.getElementById("job");
  if (current && current.dataset.jobId === id && drawn.id === id && drawn.what === what) {
    keepPreviewing(job);
    return;
  }
  const image = await preview(job);
  if (route().id !== id) return;
  redraw(
    view,
    el(
      "section",
      { id: "job", "data-job-id": job.id, "data-status": job.status },
      el("h2", {}, job.name || `Job ${job.id}`, " ", el("span", { id: "job-status", class: `status status-${job.status}`, text: job.status })),
      progressBar(job.progress),
      jobActions(job),
      el("div", { class: "columns" }, image, statsTable(job)),
      job.error ? el("div", {}, el("h3", { text: "Error" }), el("pre", { id: "job-error", class: "error", text: job.error })) : null,
      frames ? el("div", {}, el("h3", { text: "Frames" }), framesTable(frames)) : null,
    ),
  );
  drawn = { id, what };
  keepPreviewing(job);
}
