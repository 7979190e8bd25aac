// Brass dashboard: the jobs table, a job's page, the workers page and the queue panel.
// Plain DOM in ES modules, no framework, no build step. This module routes
// (#/jobs, #/jobs/<id>, #/workers), reloads the page on a timer and on the server's
// events, and takes the token from its form.

import { TOKEN_KEY, Unauthorized, api, askToken, hooks, route, say, token, view } from "./core.js";
import { showJob } from "./job.js";
import { showJobs } from "./jobs.js";
import { showWorkers } from "./workers.js";

const POLL_MS = 2000; // without the event stream
const POLL_LIVE_MS = 10000; // with it: a safety net only
let timer = null;
let soon = null;
let live = false;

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

hooks.refresh = refresh;
hooks.refreshSoon = refreshSoon;
if (token()) document.getElementById("forget-token").hidden = false;
setLive(false, `polling every ${POLL_MS / 1000} s`);
startEvents();
refresh();
