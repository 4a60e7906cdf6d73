// The panel and the WebSocket: everything but the 3D view, so the page works without three.js installed.
const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.hash.slice(1)).get("token") || "";
let ws = null, view = null, scene = null, level = "read", nextId = 1;
const pending = new Map();
const frames = { received: 0, skipped: 0 };
window.tether = { frames, level: () => level, lastStatus: null };

function text(id, value) { const el = $(id); if (el.textContent !== value) el.textContent = value; }
function fixed(x, digits) { return (typeof x === "number") ? x.toFixed(digits) : "–"; }

export function call(method, params = {}) {
  return new Promise((resolve, reject) => {
    if (!ws || ws.readyState !== WebSocket.OPEN) { reject(new Error("not connected to tether-web")); return; }
    const id = nextId++;
    pending.set(id, { resolve, reject });
    ws.send(JSON.stringify({ id, method, params }));
  });
}
window.tether.call = call;

function say(message, bad = false) { const el = $("message"); el.textContent = message; el.className = bad ? "down" : "note"; }

async function act(method, params) {
  try { const r = await call(method, params); say(`${method}: ${JSON.stringify(r)}`); }
  catch (e) { say(`${method}: ${e.message}`, true); }
}

function renderStatus(s) {
  window.tether.lastStatus = s;
  text("state", s.state);
  text("reason", s.reason || "–");
  text("job", s.job ? s.job.name : "none");
  text("progress", s.job ? `${(s.job.progress * 100).toFixed(1)} %` : "–");
  text("speed", s.job ? fixed(s.job.speed_factor, 2) : "–");
  const l = s.loop;
  text("loop", `${fixed(l.rate_hz, 0)} Hz, late p99 ${fixed(l.lateness_p99_us, 0)} µs, work p99 ${fixed(l.work_p99_us, 0)} µs, ${l.late_ticks} late`);
  const faults = s.transports.filter((t) => t.state === "faulted").map((t) => `${t.name}: ${t.reason || "faulted"}`);
  if (s.state === "fault" || s.state === "estop") faults.unshift(`${s.state}: ${s.reason || ""}`);
  text("faults", faults.length ? faults.join("; ") : "none");
  const trims = (s.planner && s.planner.trims_mm) || {};
  const table = $("trims");
  $("trims-title").hidden = Object.keys(trims).length === 0;
  for (const [cable, mm] of Object.entries(trims)) {
    let cell = document.getElementById(`trim-${cable}`);
    if (!cell) {
      const row = table.insertRow(); row.insertCell().outerHTML = `<th>${cable}</th>`;
      cell = row.insertCell(); cell.id = `trim-${cable}`;
    }
    text(cell.id, `${mm.toFixed(2)} mm`);
  }
  for (const b of document.querySelectorAll("button[data-event]")) b.disabled = !s.allowed.includes(b.dataset.event);
}

function onScene(m) {
  scene = m;
  text("machine", m.machine);
  $("trim-row").hidden = !m.access.trim;
  $("walk-row").hidden = !m.access.walk;
  const select = $("trim-cable");
  select.replaceChildren(...m.cables.map((c) => new Option(c, c)));
  if (view) view.setScene(m);
}

function onMessage(event) {
  const m = JSON.parse(event.data);
  if (m.type === "frame") {
    frames.received++; frames.skipped = m.skipped; frames.last = m.frame;
    const link = $("link");
    link.textContent = m.link.up ? "tetherd connected" : `tetherd disconnected: ${m.link.reason}`;
    link.className = m.link.up ? "up" : "down";
    text("frames", `${frames.received} shown, ${m.skipped} skipped`);
    if (m.status) renderStatus(m.status);
    if (view) view.draw(m.primitives);
  } else if (m.type === "scene") {
    onScene(m);
  } else if (m.type === "reply") {
    const p = pending.get(m.id); pending.delete(m.id);
    if (p) m.error ? p.reject(Object.assign(new Error(m.error.message), { code: m.error.code })) : p.resolve(m.result);
  } else if (m.type === "access") {
    level = m.level;
    $("controls").hidden = level !== "control";
    text("access", level === "control" ? "control" : `read-only${m.reason ? ": " + m.reason : ""}`);
    if (!m.three) noView("the 3D view needs three.js: run `make web` (Node.js and npm)");
  } else if (m.type === "error") {
    say(m.error.message, true);
  }
}

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => ws.send(JSON.stringify({ type: "hello", token }));
  ws.onmessage = onMessage;
  ws.onclose = () => {
    $("link").textContent = "tether-web unreachable, retrying…"; $("link").className = "down";
    for (const p of pending.values()) p.reject(new Error("connection to tether-web lost"));
    pending.clear();
    setTimeout(connect, 1000);
  };
}

function noView(why) { text("view-note", why); document.body.dataset.view = "none"; }

for (const b of document.querySelectorAll("button[data-event]")) {
  b.onclick = () => act(b.dataset.event, b.dataset.event === "estop" ? { reason: "e-stop from the web panel" } : {});
}
for (const b of document.querySelectorAll("button[data-walk]")) {
  b.onclick = () => act("walk", { direction: b.dataset.walk });
}
$("speed-set").onclick = () => act("set", { path: "speed_factor", value: Number($("speed-input").value) });
$("trim-add").onclick = () => act("trim", { cable: $("trim-cable").value, mm: Number($("trim-mm").value) });

import("./view.js").then((module) => {
  view = new module.View($("view"));
  text("view-note", "");
  document.body.dataset.view = "ready";
  if (scene) view.setScene(scene);
}).catch((e) => noView(`the 3D view needs three.js: run \`make web\` (Node.js and npm) (${e.message})`));
connect();
