// Brass dashboard: the workers page.

import { ago, el, getJSON, route, view, when } from "./core.js";

// --- the workers page

export async function showWorkers() {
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
