// The panel and the WebSocket: everything but the 3D view, so the page works without three.js installed.
// tether-web decides what the panel offers (the forms, from tetherd's schema) and, every frame, which controls
// are disabled and why: this file only renders them and sends the calls.
const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.hash.slice(1)).get("token") || "";
const OTHER_PATH = ":other";  // the program list's last choice, a path typed by hand (a listed path starts with /)
let ws = null, view = null, scene = null, level = "read", nextId = 1;
const pending = new Map();
const frames = { received: 0, skipped: 0 };
window.tether = { frames, level: () => level, lastStatus: null, lastFrame: null };

function text(id, value) { const el = $(id); if (el.textContent !== value) el.textContent = value; }
function fixed(x, digits) { return (typeof x === "number") ? x.toFixed(digits) : "–"; }
function element(tag, props = {}, children = []) {
  const el = Object.assign(document.createElement(tag), props);
  el.append(...children);
  return el;
}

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
  try { const r = await call(method, params); say(`${method}: ${JSON.stringify(r)}`); return r; }
  catch (e) { say(`${method}: ${e.message}`, true); return null; }
}

// ----- status and frames --------------------------------------------------------------------------------------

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
  $("trims-title").hidden = Object.keys(trims).length === 0;
  for (const [cable, mm] of Object.entries(trims)) text(row("trims", `trim-${cable}`, cable).id, `${mm.toFixed(2)} mm`);
}

function row(table, id, label) {
  // The value cell of a two-column row, made on first use.
  let cell = document.getElementById(id);
  if (!cell) {
    const tr = $(table).insertRow();
    tr.append(element("th", { textContent: label }));
    cell = tr.insertCell(); cell.id = id;
  }
  return cell;
}

function renderControls(disabled) {
  for (const b of document.querySelectorAll("button[data-control]")) {
    const why = disabled[b.dataset.control], title = why || b.dataset.help || "";
    if (b.disabled !== (why !== undefined)) b.disabled = why !== undefined;
    if (b.title !== title) b.title = title;
  }
}

// The panel's text is redrawn at most this often (each redraw repaints the page, which on a machine without a GPU
// costs the CPUs tetherd runs on), and at once when the state or the allowed controls change.
const PANEL_MS = 200;
let panelAt = 0, panelKey = "";

function onFrame(m) {
  frames.received++; frames.skipped = m.skipped; frames.last = m.frame;
  window.tether.lastFrame = m;
  if (view) view.draw(m);
  const disabled = m.link.up ? m.disabled || {} : everyControl("tetherd is not connected");
  const key = `${m.link.up} ${m.status && m.status.state} ${Object.keys(disabled).join()}`;
  const now = performance.now();
  if (key === panelKey && now - panelAt < PANEL_MS) return;
  panelKey = key; panelAt = now;
  const link = $("link");
  text("link", m.link.up ? "tetherd connected" : `tetherd disconnected: ${m.link.reason}`);
  link.className = m.link.up ? "up" : "down";
  text("frames", `${frames.received} received, ${m.skipped} skipped`);
  if (m.status) renderStatus(m.status);
  for (const [key, value] of Object.entries(m.readout || {})) text(row("readout", `readout-${key}`, key).id, value);
  renderLegend(m.legend);
  renderControls(disabled);
}

function everyControl(why) {
  return Object.fromEntries([...document.querySelectorAll("button[data-control]")].map((b) => [b.dataset.control, why]));
}

// ----- the scene: the machine's forms --------------------------------------------------------------------------

function onScene(m) {
  scene = m;
  text("machine", m.machine);
  $("speed-row").hidden = !m.speed_factor;
  $("readout").replaceChildren();
  $("forms").replaceChildren(...m.forms.map(renderForm));
  if (level === "control") listPrograms();
  if (view) view.setScene(m);
}

function renderLegend(legend) {
  $("legend").hidden = !legend;
  if (!legend) return;
  text("legend-title", legend.title); text("legend-low", legend.low); text("legend-high", legend.high);
  const bar = `linear-gradient(to right, ${legend.colors.join(", ")})`;
  if ($("legend-bar").dataset.bar !== bar) { $("legend-bar").style.background = bar; $("legend-bar").dataset.bar = bar; }
}

const fieldId = (form, name) => `field-${form.replaceAll(".", "-")}-${name}`;

function renderInput(form, f) {
  const id = fieldId(form.id, f.name);
  let input;
  if (f.type === "select") {
    input = element("select", { id }, f.options.map((o) => new Option(o === "" ? "–" : o, o)));
    if (f.value !== null && f.value !== undefined) input.value = f.value;
  } else if (f.type === "checkbox") {
    input = element("input", { id, type: "checkbox", checked: Boolean(f.value) });
  } else {
    input = element("input", { id, type: f.type === "number" ? "number" : "text",
                               value: f.value === null || f.value === undefined ? "" : String(f.value),
                               placeholder: f.optional ? "–" : "" });
    if (f.type === "number") {
      input.step = "any";
      if (f.minimum !== undefined) input.min = f.minimum;
      if (f.maximum !== undefined) input.max = f.maximum;
    }
  }
  input.dataset.field = f.name;
  input.dataset.kind = f.type;
  return element("label", { title: f.help, className: f.type === "checkbox" ? "field check" : "field" },
                 [element("span", { textContent: f.label }), input, element("span", { className: "unit", textContent: f.unit })]);
}

function renderForm(form) {
  const box = element("fieldset", { className: "form" }, [element("legend", { textContent: form.title, title: form.summary })]);
  box.dataset.form = form.id;
  if (form.fields.length) box.append(element("div", { className: "fields" }, form.fields.map((f) => renderInput(form, f))));
  const buttons = form.actions.map((a) => {
    const b = element("button", { textContent: a.label });
    b.dataset.control = a.id; b.dataset.help = form.summary;
    // The form's own method sends its fields; another action (loading a landing) sends only its params.
    b.onclick = () => act(a.method, a.method === form.id ? { ...gather(box), ...a.params } : a.params);
    return b;
  });
  box.append(element("div", { className: "row" }, buttons));
  return box;
}

function gather(box) {
  // A blank field is not sent: tetherd's default, or the value in force, applies.
  const params = {};
  for (const input of box.querySelectorAll("[data-field]")) {
    const kind = input.dataset.kind, name = input.dataset.field;
    if (kind === "checkbox") params[name] = input.checked;
    else if (input.value !== "") params[name] = kind === "number" ? Number(input.value) : input.value;
  }
  return params;
}

// ----- loading a program --------------------------------------------------------------------------------------

async function listPrograms() {
  let listing;
  try { listing = await call("programs"); } catch (e) { text("program-note", `cannot list programs: ${e.message}`); return; }
  const select = $("program"), before = select.value;
  const groups = new Map();
  for (const f of listing.files) {
    if (!groups.has(f.folder)) groups.set(f.folder, element("optgroup", { label: f.folder }));
    groups.get(f.folder).append(new Option(f.name, f.path));
  }
  const pick = new Option("pick a program file…", "");
  pick.disabled = true;
  select.replaceChildren(pick, ...groups.values(), new Option("another path…", OTHER_PATH));
  select.value = [...select.options].some((o) => o.value === before) ? before
    : listing.files.length ? "" : OTHER_PATH;
  $("program-path-row").hidden = select.value !== OTHER_PATH;
  const notes = [...listing.errors, ...(listing.truncated ? [`the first ${listing.files.length} files`] : [])];
  text("program-note", listing.files.length ? notes.join("; ") : `no program files in ${listing.folders.join(", ")}`);
}

$("program").onchange = () => { $("program-path-row").hidden = $("program").value !== OTHER_PATH; };
$("programs-refresh").onclick = listPrograms;
$("load").onclick = () => {
  const chosen = $("program").value;
  const path = chosen === OTHER_PATH ? $("program-path").value.trim() : chosen;
  if (!path) { say("load: pick a program file or type its path", true); return; }
  act("load", { path });
};

// ----- the connection -----------------------------------------------------------------------------------------

function onMessage(event) {
  const m = JSON.parse(event.data);
  if (m.type === "frame") {
    onFrame(m);
  } else if (m.type === "scene") {
    onScene(m);
  } else if (m.type === "reply") {
    const p = pending.get(m.id); pending.delete(m.id);
    if (p) m.error ? p.reject(Object.assign(new Error(m.error.message), { code: m.error.code })) : p.resolve(m.result);
  } else if (m.type === "access") {
    level = m.level;
    $("controls").hidden = level !== "control";
    text("access", level === "control" ? "control" : `read-only${m.reason ? ": " + m.reason : ""}`);
    if (level === "control" && scene) listPrograms();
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
    renderControls(everyControl("tether-web is unreachable"));
    for (const p of pending.values()) p.reject(new Error("connection to tether-web lost"));
    pending.clear();
    setTimeout(connect, 1000);
  };
}

function noView(why) { text("view-note", why); document.body.dataset.view = "none"; }

for (const b of document.querySelectorAll("button[data-event]")) {
  b.onclick = () => act(b.dataset.event, b.dataset.event === "estop" ? { reason: "e-stop from the web panel" } : {});
}
$("speed-set").onclick = () => act("set", { path: "speed_factor", value: Number($("speed-input").value) });

import("./view.js").then((module) => {
  view = new module.View($("view"));
  text("view-note", "");
  document.body.dataset.view = "ready";
  if (scene) view.setScene(scene);
}).catch((e) => noView(`the 3D view needs three.js: run \`make web\` (Node.js and npm) (${e.message})`));
connect();
