// Brass dashboard: the jobs table, a job's page, the workers page and the queue panel.
// Plain DOM, no framework, no build step. Every request goes to this server's /v1 API
// with the token (if the server wants one) in the Authorization header: the token is
// kept in sessionStorage and never put in a URL. Images are fetched the same way and
// shown as blob: URLs. Text from the API is set with textContent, never as HTML.
"use strict";

(() => {
  const TOKEN_KEY = "brass.token";
  const FORMATS = ["png", "exr", "tiff", "jpg"];
  const POLL_MS = 2000; // without the event stream
  const POLL_LIVE_MS = 10000; // with it: a safety net only
  const MAX_THUMBS = 200; // blob URLs kept for thumbnails
  const FINISHED = new Set(["succeeded", "failed", "cancelled"]);

  const view = document.getElementById("view");
  const thumbs = new Map(); // job id -> blob URL, or null once the image is gone
  const state = { status: "", text: "", sort: "created_at", dir: -1 };
  let timer = null;
  let soon = null;
  let live = false;
  let framesMissing = false; // the server has no GET /v1/jobs/{id}/frames

  // --- small helpers

  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs)) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "text") node.textContent = value;
      else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
      else node.setAttribute(key, value === true ? "" : value);
    }
    for (const child of children.flat()) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  // An action's outcome stays until the next one; a failed load goes once a load works.
  function say(text, isError = false, kind = "action") {
    const box = document.getElementById("message");
    box.textContent = text;
    box.className = isError ? "error" : "";
    box.dataset.kind = kind;
  }

  function when(iso) {
    return iso ? new Date(iso).toLocaleString() : "—";
  }

  function seconds(a, b) {
    if (!a) return "—";
    const end = b ? new Date(b) : new Date();
    return `${((end - new Date(a)) / 1000).toFixed(1)} s`;
  }

  function ago(iso) {
    return `${Math.max(0, Math.round((Date.now() - new Date(iso)) / 1000))} s ago`;
  }

  // --- the API, with the token

  class Unauthorized extends Error {}

  function token() {
    return sessionStorage.getItem(TOKEN_KEY);
  }

  async function api(path, { method = "GET", body, headers = {}, signal } = {}) {
    const sent = { ...headers };
    const t = token();
    if (t) sent.Authorization = `Bearer ${t}`;
    if (body !== undefined) sent["Content-Type"] = "application/json";
    const r = await fetch(path, {
      method,
      headers: sent,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
      signal,
    });
    if (r.status === 401) {
      askToken(t ? "The server refused this token: type it again." : "");
      throw new Unauthorized("the API needs a token");
    }
    return r;
  }

  async function failure(r) {
    let detail = `${r.status} ${r.statusText}`;
    try {
      const problem = await r.json();
      detail = problem.detail || problem.title || detail;
    } catch (_) {
      // not JSON: the status line says enough
    }
    const error = new Error(detail);
    error.status = r.status;
    return error;
  }

  async function getJSON(path) {
    const r = await api(path);
    if (!r.ok) throw await failure(r);
    return r.json();
  }

  async function blobURL(path) {
    const r = await api(path);
    if (!r.ok) throw await failure(r);
    return URL.createObjectURL(await r.blob());
  }

  // --- the token prompt

  function askToken(why) {
    sessionStorage.removeItem(TOKEN_KEY);
    document.getElementById("token-panel").hidden = false;
    document.getElementById("token-error").textContent = why;
    document.getElementById("forget-token").hidden = true;
    document.getElementById("token-input").focus();
  }

  document.getElementById("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const input = document.getElementById("token-input");
    sessionStorage.setItem(TOKEN_KEY, input.value.trim());
    input.value = "";
    document.getElementById("token-panel").hidden = true;
    document.getElementById("forget-token").hidden = false;
    startEvents();
    refresh();
  });

  document.getElementById("forget-token").addEventListener("click", () => {
    askToken("");
  });

  // --- live updates: the event stream where the server has one, polling always

  function setLive(on, how) {
    live = on;
    document.getElementById("live").textContent = how;
  }

  function refreshSoon() {
    clearTimeout(soon);
    soon = setTimeout(refresh, 250);
  }

  // EventSource cannot send an Authorization header, so the stream is read with fetch.
  let lastEventId = null;
  let streaming = false;

  async function startEvents() {
    if (streaming) return;
    streaming = true;
    try {
      const headers = { Accept: "text/event-stream" };
      if (lastEventId) headers["Last-Event-ID"] = lastEventId;
      const r = await api("v1/events", { headers });
      const type = r.headers.get("content-type") || "";
      if (!r.ok || !type.startsWith("text/event-stream")) {
        setLive(false, `polling every ${POLL_MS / 1000} s`);
        return; // no stream on this server (404), or none to spare (503)
      }
      setLive(true, "live");
      await readEvents(r.body.getReader());
    } catch (_) {
      // the stream ended or failed: poll, and try again below
    } finally {
      streaming = false;
    }
    setLive(false, `polling every ${POLL_MS / 1000} s`);
    if (lastEventId !== null) setTimeout(startEvents, 3000); // it streamed: reconnect
  }

  async function readEvents(reader) {
    const decoder = new TextDecoder();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      // sse-starlette ends lines with CRLF; the format allows CR, LF or CRLF
      buffer = (buffer + decoder.decode(value, { stream: true })).replace(/\r\n?/g, "\n");
      let end;
      while ((end = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, end);
        buffer = buffer.slice(end + 2);
        for (const line of block.split("\n")) {
          if (line.startsWith("id:")) lastEventId = line.slice(3).trim();
        }
        if (lastEventId === null) lastEventId = "";
        if (/^data:/m.test(block)) refreshSoon();
      }
    }
  }

  // --- routing: #/jobs, #/jobs/<id>, #/workers

  function route() {
    const parts = location.hash.replace(/^#\/?/, "").split("/");
    if (parts[0] === "workers") return { page: "workers" };
    if (parts[0] === "jobs" && /^[0-9a-f]{32}$/.test(parts[1] || "")) {
      return { page: "job", id: parts[1] };
    }
    return { page: "jobs" };
  }

  async function refresh() {
    clearTimeout(timer);
    const where = route();
    document.body.dataset.page = where.page;
    for (const link of document.querySelectorAll("nav a")) {
      link.classList.toggle("current", link.id === `nav-${where.page === "workers" ? "workers" : "jobs"}`);
    }
    try {
      if (where.page === "workers") await showWorkers();
      else if (where.page === "job") await showJob(where.id);
      else await showJobs();
      if (document.getElementById("message").dataset.kind === "load") say("");
    } catch (error) {
      if (!(error instanceof Unauthorized)) say(`Could not load the page: ${error.message}`, true, "load");
      if (error instanceof Unauthorized) return; // until a token is typed
    }
    timer = setTimeout(refresh, live ? POLL_LIVE_MS : POLL_MS);
  }

  window.addEventListener("hashchange", () => {
    view.replaceChildren();
    say("");
    refresh();
  });

  // --- thumbnails (fetched with the token, shown as blob: URLs)

  function thumbnail(job) {
    const img = el("img", { class: "thumb", alt: `job ${job.id.slice(0, 8)}`, "data-thumb": job.id });
    if (job.status !== "succeeded") return el("span", { class: "no-thumb", text: "—" });
    if (thumbs.has(job.id)) {
      const url = thumbs.get(job.id);
      if (url === null) return el("span", { class: "no-thumb", text: "expired" });
      img.src = url;
      return img;
    }
    thumbs.set(job.id, undefined);
    blobURL(`${job.links.image}?format=png`)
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

  function framesText(job) {
    const f = job.frames;
    if (f && typeof f === "object" && "total" in f) return `${f.done ?? 0} / ${f.total}`;
    if (typeof job.frames_total === "number") return `${job.frames_done ?? 0} / ${job.frames_total}`;
    return "—"; // the server's job JSON does not count frames
  }

  function labelsOf(job) {
    const labels = job.labels || {};
    const pairs = Array.isArray(labels) ? labels : Object.entries(labels).map(([k, v]) => `${k}=${v}`);
    return pairs;
  }

  function progressBar(value) {
    return el(
      "span",
      { class: "progress" },
      el("progress", { max: "1", value: String(value ?? 0) }),
      el("span", { class: "pct", text: `${Math.round((value ?? 0) * 100)}%` }),
    );
  }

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
          refresh();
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
        refreshSoon();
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
            refresh();
          },
        });
      }),
    );
  }

  async function showJobs() {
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
    refresh();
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
      rows.push([key, statText(value)]);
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

  async function showJob(id) {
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

  // --- the workers page

  async function showWorkers() {
    const { workers } = await getJSON("v1/workers");
    if (route().page !== "workers") return;
    const titles = ["Worker", "Host", "Device", "Tags", "State", "Current job", "Jobs done", "Last heartbeat"];
    view.replaceChildren(
      el(
        "table",
        { id: "workers" },
        el("thead", {}, el("tr", {}, titles.map((t) => el("th", { text: t })))),
        el("tbody", {}, workers.length
          ? workers.map((w) =>
              el("tr", { "data-worker-id": w.id, "data-state": w.state, class: w.state === "lost" ? "lost" : null },
                el("td", { text: w.id }),
                el("td", { text: w.host }),
                el("td", { text: w.device || "—" }),
                el("td", { text: (w.tags || []).join(", ") || "—" }),
                el("td", {},
                  el("span", { class: `state state-${w.state}`, text: w.state === "lost" ? "LOST" : w.state }),
                  w.healthy === false ? el("span", { class: "problem", text: ` unhealthy: ${w.problem}` }) : null),
                el("td", {}, w.current_job ? el("a", { href: `#/jobs/${w.current_job}`, text: w.current_job.slice(0, 12) }) : "—"),
                el("td", { class: "num", text: w.jobs_done }),
                el("td", { title: when(w.last_heartbeat), text: ago(w.last_heartbeat) }),
              ))
          : [el("tr", {}, el("td", { colspan: String(titles.length), class: "empty", text: "no workers" }))]),
      ),
    );
  }

  if (token()) document.getElementById("forget-token").hidden = false;
  setLive(false, `polling every ${POLL_MS / 1000} s`);
  startEvents();
  refresh();
})();
