// Brass dashboard, the shared parts: DOM and text helpers, the API with the token,
// the token prompt, the route. Every request goes to this server's /v1 API with the
// token (if the server wants one) in the Authorization header: the token is kept in
// sessionStorage and never put in a URL. Text from the API is set with textContent,
// never as HTML.

export const TOKEN_KEY = "brass.token";
export const FINISHED = new Set(["succeeded", "failed", "cancelled"]);
export const view = document.getElementById("view");
// Set by app.js: reload the current page now, or in a moment (many changes at once).
export const hooks = { refresh: () => {}, refreshSoon: () => {} };

// --- small helpers

export function el(tag, attrs = {}, ...children) {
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
export function say(text, isError = false, kind = "action") {
  const box = document.getElementById("message");
  box.textContent = text;
  box.className = isError ? "error" : "";
  box.dataset.kind = kind;
}

export function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "—";
}

export function seconds(a, b) {
  if (!a) return "—";
  const end = b ? new Date(b) : new Date();
  return `${((end - new Date(a)) / 1000).toFixed(1)} s`;
}

export function ago(iso) {
  return `${Math.max(0, Math.round((Date.now() - new Date(iso)) / 1000))} s ago`;
}

// --- the API, with the token

export class Unauthorized extends Error {}

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export async function api(path, { method = "GET", body, headers = {}, signal } = {}) {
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

export async function failure(r) {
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

export async function getJSON(path) {
  const r = await api(path);
  if (!r.ok) throw await failure(r);
  return r.json();
}

export async function blobURL(path) {
  const r = await api(path);
  if (!r.ok) throw await failure(r);
  return URL.createObjectURL(await r.blob());
}

// --- the token prompt

export function askToken(why) {
  sessionStorage.removeItem(TOKEN_KEY);
  document.getElementById("token-panel").hidden = false;
  document.getElementById("token-error").textContent = why;
  document.getElementById("forget-token").hidden = true;
  document.getElementById("token-input").focus();
}

// --- routing: #/jobs, #/jobs/<id>, #/workers

export function route() {
  const parts = location.hash.replace(/^#\/?/, "").split("/");
  if (parts[0] === "workers") return { page: "workers" };
  if (parts[0] === "jobs" && /^[0-9a-f]{32}$/.test(parts[1] || "")) {
    return { page: "job", id: parts[1] };
  }
  return { page: "jobs" };
}


// The live preview of the frame a job renders (api.md's links are self and image only).
export function previewURL(job) {
  return `${job.links.self}/preview`;
}

// A finished job's picture: its PNG; a many-frame job's image is an archive, so its
// preview (the last frame, scaled) instead.
export function pictureURL(job) {
  return job.frames ? previewURL(job) : `${job.links.image}?format=png`;
}

export function framesText(job) {
  const f = job.frames;
  if (f && typeof f === "object" && "total" in f) return `${f.done ?? 0} / ${f.total}`;
  if (typeof job.frames_total === "number") return `${job.frames_done ?? 0} / ${job.frames_total}`;
  return "—"; // the server's job JSON does not count frames
}

export function labelsOf(job) {
  const labels = job.labels || {};
  const pairs = Array.isArray(labels) ? labels : Object.entries(labels).map(([k, v]) => `${k}=${v}`);
  return pairs;
}

export function progressBar(value) {
  return el(
    "span",
    { class: "progress" },
    el("progress", { max: "1", value: String(value ?? 0) }),
    el("span", { class: "pct", text: `${Math.round((value ?? 0) * 100)}%` }),
  );
}

// --- redrawing a page without taking a field from the user

// Put ``fresh`` (nodes) in place of ``parent``'s children. Where the focused element
// (the field someone is typing in) is inside, it and its ancestors are kept and
// updated in place rather than replaced, so the focus, the caret and the typed text
// stay; every other node is replaced. The kept nodes keep their own listeners: a
// control's handler reads the fields it needs by id, not from its closure.
export function redraw(parent, ...fresh) {
  const active = document.activeElement;
  if (!active || active === document.body || !parent.contains(active)) {
    parent.replaceChildren(...fresh);
    return;
  }
  patchChildren(parent, fresh, active);
}

function patchChildren(parent, fresh, active) {
  const old = [...parent.childNodes];
  fresh.forEach((node, i) => {
    if (i >= old.length) parent.append(node);
    else if (old[i].contains(active) && sameKind(old[i], node)) patchNode(old[i], node, active);
    else old[i].replaceWith(node);
  });
  for (const extra of old.slice(fresh.length)) extra.remove();
}

function sameKind(a, b) {
  return a.nodeName === b.nodeName && (a.id || "") === (b.id || "");
}

function patchNode(old, fresh, active) {
  for (const { name } of [...old.attributes]) {
    if (!fresh.hasAttribute(name)) old.removeAttribute(name);
  }
  for (const { name, value } of [...fresh.attributes]) {
    if (old === active && name === "value") continue; // what the user typed wins
    if (old.getAttribute(name) !== value) old.setAttribute(name, value);
  }
  if (old !== active) patchChildren(old, [...fresh.childNodes], active);
}
