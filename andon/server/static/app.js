// andon operator page: plain JS, no build step. State comes from the control WebSocket
// (/ws/control): the full document on connect and after every change, from any operator.
// Edits go back over the same socket with the version they were based on (the server's
// stale-edit rule refuses a stale edit of a field another operator changed).
"use strict";

const A = (window.andon = {
  doc: null, plan: null, presets: [], sessions: [], selected: null, ws: null,
  connected: false, reconnects: 0, retry: 0, nextId: 1, pending: new Map(),
  colours: null, previewBusy: false, lastProbe: null,
});
const $ = (id) => document.getElementById(id);
const clientId = sessionStorage.andonClient ||
  (sessionStorage.andonClient = "page-" + Math.random().toString(36).slice(2, 10));

// -- tokens, REST ---------------------------------------------------------------------------

function token() {
  const q = new URLSearchParams(location.search).get("token");
  if (q) localStorage.andonToken = q;
  return localStorage.andonToken || "";
}

function headers(extra) {
  const h = Object.assign({ "X-Andon-Client": clientId }, extra || {});
  const t = token();
  if (t) h["X-Andon-Token"] = t;
  return h;
}

async function api(method, path, body) {
  const init = { method, headers: headers(body === undefined ? {} : { "Content-Type": "application/json" }) };
  if (body !== undefined) init.body = JSON.stringify(body);
  const r = await fetch(path, init);
  if (r.status === 401) $("token-box").hidden = false;
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new Error(detail);
  }
  return r;
}

let errorTimer = null;
function showError(text) {
  const el = $("error");
  el.textContent = text;
  el.hidden = false;
  clearTimeout(errorTimer);
  errorTimer = setTimeout(() => { el.hidden = true; }, 6000);
}

// -- the control socket -----------------------------------------------------------------------

function setStatus(ok, text) {
  const el = $("status");
  el.textContent = text;
  el.className = "status " + (ok ? "good" : "bad");
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const t = token();
  const ws = new WebSocket(`${proto}://${location.host}/ws/control` + (t ? "?token=" + encodeURIComponent(t) : ""));
  A.ws = ws;
  ws.onopen = () => {
    A.connected = true;
    A.retry = 0;
    setStatus(true, "connected");
  };
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => {
    if (A.ws !== ws) return;
    A.connected = false;
    A.reconnects += 1;
    const wait = Math.min(4000, 250 * 2 ** Math.min(A.retry++, 4));
    setStatus(false, `connection lost — reconnecting in ${(wait / 1000).toFixed(1)} s`);
    for (const [, p] of A.pending) p.reject(new Error("connection lost"));
    A.pending.clear();
    setTimeout(connect, wait);
  };
}

function request(msg) {
  return new Promise((resolve, reject) => {
    if (!A.connected) {
      showError("not connected: the edit was not sent");
      reject(new Error("not connected"));
      return;
    }
    const id = String(A.nextId++);
    A.pending.set(id, { resolve, reject });
    A.ws.send(JSON.stringify(Object.assign({ id, client: clientId }, msg)));
  });
}

function edit(ops) {
  const base = A.doc ? A.doc.version : null;
  return request({ type: "edit", base_version: base, ops }).catch((e) => showError(e.message));
}

function onMessage(m) {
  if (m.type === "state") {
    A.doc = m;
    renderState();
  } else if (m.type === "scene") {
    A.plan = m.plan;
    $("scene-name").textContent = m.name ? `${m.name} (${m.scene_id})` : m.scene_id;
    renderBaked();
    drawPlan();
  } else if (m.type === "presets") {
    A.presets = m.presets;
    renderPresets();
  } else if (m.type === "sessions") {
    A.sessions = m.sessions;
    renderSessions();
  } else if (m.type === "ack" || m.type === "error" || m.type === "pong") {
    const p = A.pending.get(String(m.id));
    if (p) {
      A.pending.delete(String(m.id));
      if (m.type === "error") p.reject(new Error(m.message));
      else p.resolve(m);
    } else if (m.type === "error") {
      showError(m.message);
    }
  }
}

// -- lights ------------------------------------------------------------------------------------

function lights() { return A.doc && A.doc.state ? A.doc.state.lights : []; }
function light(id) { return lights().find((l) => l.id === id) || null; }

function isOn(l) {
  const d = A.doc;
  if (!l.enabled || d.mute.includes(l.id)) return false;
  return d.solo.length === 0 || d.solo.includes(l.id);
}

function toHex(rgb) {
  return "#" + rgb.map((c) => Math.round(Math.max(0, Math.min(1, c)) * 255).toString(16).padStart(2, "0")).join("");
}
function fromHex(hex) {
  return [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16) / 255);
}

function renderState() {
  const d = A.doc;
  $("version").textContent = d.version;
  $("fading").hidden = !d.fading;
  $("fading").textContent = d.fading ? `fading to “${d.fading.preset}”` : "";
  const ul = $("lights");
  ul.textContent = "";
  for (const l of lights()) {
    const li = document.createElement("li");
    li.dataset.id = l.id;
    li.className = (l.id === A.selected ? "selected " : "") + (isOn(l) ? "" : "off");
    const sw = document.createElement("span");
    sw.style.cssText = `display:inline-block;width:10px;height:10px;border-radius:5px;background:${toHex(l.color)}`;
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = `${l.id} (${l.kind})`;
    const solo = button("S", "solo (A/B: hear only the soloed lights)", d.solo.includes(l.id), () =>
      edit([{ op: "solo", id: l.id, on: !d.solo.includes(l.id) }]));
    solo.dataset.role = "solo";
    const mute = button("M", "mute", d.mute.includes(l.id), () =>
      edit([{ op: "mute", id: l.id, on: !d.mute.includes(l.id) }]));
    mute.dataset.role = "mute";
    const del = button("✕", "remove this light", false, () => edit([{ op: "remove_light", id: l.id }]));
    del.dataset.role = "remove";
    li.append(sw, name, solo, mute, del);
    li.addEventListener("click", (ev) => {
      if (ev.target.tagName === "BUTTON") return;
      A.selected = l.id;
      renderState();
    });
    ul.append(li);
  }
  if (A.selected && !light(A.selected)) A.selected = null;
  if (!A.selected && lights().length) A.selected = lights()[0].id;
  renderEditor();
  setField("tone-r", d.state.tone[0]);
  setField("tone-g", d.state.tone[1]);
  setField("tone-b", d.state.tone[2]);
  setField("glare-sigma", d.state.glare.sigma);
  setField("glare-strength", d.state.glare.strength);
  renderBaked();
  drawPlan();
}

function button(text, title, on, fn) {
  const b = document.createElement("button");
  b.textContent = text;
  b.title = title;
  if (on) b.classList.add("on");
  b.addEventListener("click", fn);
  return b;
}

function setField(id, value) {
  const el = $(id);
  if (document.activeElement === el) return; // never overwrite what the operator is typing
  if (el.type === "checkbox") el.checked = !!value;
  else if (el.type === "color") el.value = toHex(value);
  else el.value = value === null || value === undefined ? "" : +(+value).toFixed(4);
}

function renderEditor() {
  const l = A.selected ? light(A.selected) : null;
  const fs = $("editor");
  fs.disabled = !l;
  $("editor-id").textContent = l ? l.id : "—";
  if (!l) return;
  fs.dataset.kind = l.kind;
  setField("f-intensity", l.intensity);
  setField("f-color", l.color);
  setField("f-radius", l.radius);
  ["x", "y", "z"].forEach((k, i) => {
    setField("f-pos-" + k, l.position[i]);
    setField("f-dir-" + k, l.direction[i]);
  });
  if (l.kind === "spot") { setField("f-inner", l.inner_angle); setField("f-outer", l.outer_angle); }
  if (l.kind === "emitter") { setField("f-transparency", l.transparency); setField("f-shell", l.shell_radius); }
  setField("f-shadows", l.shadows);
  setField("f-enabled", l.enabled);
}

function number(id) {
  const v = parseFloat($(id).value);
  return Number.isFinite(v) ? v : null;
}

function bindLightField(id, build) {
  $(id).addEventListener("change", () => {
    const l = light(A.selected);
    if (!l) return;
    const set = build(l);
    if (set) edit([{ op: "update_light", id: l.id, set }]);
  });
}

bindLightField("f-intensity", () => ({ intensity: number("f-intensity") }));
bindLightField("f-color", () => ({ color: fromHex($("f-color").value) }));
bindLightField("f-radius", () => ({ radius: number("f-radius") }));
for (const k of ["x", "y", "z"]) {
  bindLightField("f-pos-" + k, () => ({ position: ["x", "y", "z"].map((c) => number("f-pos-" + c)) }));
  bindLightField("f-dir-" + k, () => ({ direction: ["x", "y", "z"].map((c) => number("f-dir-" + c)) }));
}
bindLightField("f-inner", () => ({ inner_angle: number("f-inner") }));
bindLightField("f-outer", () => ({ outer_angle: number("f-outer") }));
bindLightField("f-transparency", () => ({ transparency: number("f-transparency") }));
bindLightField("f-shell", () => ({ shell_radius: number("f-shell") }));
bindLightField("f-shadows", () => ({ shadows: $("f-shadows").checked }));
bindLightField("f-enabled", () => ({ enabled: $("f-enabled").checked }));

for (const c of ["r", "g", "b"]) {
  $("tone-" + c).addEventListener("change", () =>
    edit([{ op: "set_tone", tone: ["r", "g", "b"].map((k) => number("tone-" + k)) }]));
}
$("glare-sigma").addEventListener("change", () => edit([{ op: "set_glare", sigma: number("glare-sigma") }]));
$("glare-strength").addEventListener("change", () => edit([{ op: "set_glare", strength: number("glare-strength") }]));

$("add-light").addEventListener("click", () => {
  const kind = $("new-kind").value;
  let id = $("new-id").value.trim();
  if (!id) {
    let n = 1;
    while (light(`${kind}${n}`)) n += 1;
    id = `${kind}${n}`;
  }
  const b = A.plan ? A.plan.bounds : [0, 0, 1, 1];
  const z = A.plan ? A.plan.z_range[0] + 0.8 * (A.plan.z_range[1] - A.plan.z_range[0] || 2) : 2;
  const l = { kind, id, position: [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, z], intensity: 100 };
  if (kind === "emitter") l.shell_material = A.plan && A.plan.materials.includes("emitter") ? "emitter" : A.plan.materials[0];
  edit([{ op: "add_light", light: l }]).then(() => { A.selected = id; $("new-id").value = ""; renderState(); });
});

// -- baked lights ------------------------------------------------------------------------------

function renderBaked() {
  const box = $("baked");
  const ids = A.plan ? A.plan.baked : [];
  if (!ids.length || !A.doc) {
    box.innerHTML = '<p class="muted">none in this scene</p>';
    return;
  }
  if (box.dataset.ids !== ids.join(",")) {
    box.textContent = "";
    box.dataset.ids = ids.join(",");
    for (const id of ids) {
      const row = document.createElement("div");
      row.className = "row";
      row.innerHTML = `<span>${id}</span> scale <input type="number" step="0.05" min="0" id="baked-scale-${id}"> <input type="color" id="baked-color-${id}">`;
      box.append(row);
      $("baked-scale-" + id).addEventListener("change", () =>
        edit([{ op: "set_baked", id, scale: number("baked-scale-" + id) }]));
      $("baked-color-" + id).addEventListener("change", () =>
        edit([{ op: "set_baked", id, color: fromHex($("baked-color-" + id).value) }]));
    }
  }
  for (const id of ids) {
    const b = A.doc.state.baked[id] || { scale: 1, color: [1, 1, 1] };
    setField("baked-scale-" + id, b.scale);
    setField("baked-color-" + id, b.color);
  }
}

// -- presets -----------------------------------------------------------------------------------

function renderPresets() {
  const ul = $("presets");
  ul.textContent = "";
  for (const p of A.presets) {
    const li = document.createElement("li");
    li.dataset.name = p.name;
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = p.name;
    const recall = button("recall", "cross-fade to this cue", false, () =>
      request({ type: "preset.recall", name: p.name, fade: number("preset-fade") || 0 }).catch((e) => showError(e.message)));
    recall.dataset.role = "recall";
    const del = button("✕", "delete this cue", false, () =>
      request({ type: "preset.delete", name: p.name }).catch((e) => showError(e.message)));
    del.dataset.role = "delete";
    li.append(name, recall, del);
    ul.append(li);
  }
}

$("preset-save").addEventListener("click", () => {
  const name = $("preset-name").value.trim();
  if (!name) { showError("give the preset a name"); return; }
  request({ type: "preset.save", name }).then(() => { $("preset-name").value = ""; }).catch((e) => showError(e.message));
});

// -- the plan ----------------------------------------------------------------------------------

function planTransform() {
  const c = $("plan");
  const b = A.plan ? A.plan.bounds : [-1, -1, 1, 1];
  const pad = 0.08 * Math.max(b[2] - b[0], b[3] - b[1], 0.5);
  const x0 = b[0] - pad, y0 = b[1] - pad, x1 = b[2] + pad, y1 = b[3] + pad;
  const s = Math.min(c.width / (x1 - x0), c.height / (y1 - y0));
  const ox = (c.width - s * (x1 - x0)) / 2, oy = (c.height - s * (y1 - y0)) / 2;
  return {
    toCanvas: (x, y) => [ox + s * (x - x0), c.height - (oy + s * (y - y0))],
    toWorld: (px, py) => [x0 + (px - ox) / s, y0 + (c.height - py - oy) / s],
  };
}

// Viewport coordinates of a world point on the plan (for tools and tests).
A.planPoint = (x, y) => {
  const c = $("plan");
  const r = c.getBoundingClientRect();
  const [px, py] = planTransform().toCanvas(x, y);
  return { x: r.left + (px * r.width) / c.width, y: r.top + (py * r.height) / c.height };
};

function drawPlan() {
  const c = $("plan");
  const g = c.getContext("2d");
  const t = planTransform();
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#3c4350";
  g.lineWidth = 1;
  if (A.plan) {
    g.beginPath();
    for (const [ax, ay, bx, by] of A.plan.segments) {
      const [p, q] = t.toCanvas(ax, ay);
      const [r, s] = t.toCanvas(bx, by);
      g.moveTo(p, q);
      g.lineTo(r, s);
    }
    g.stroke();
  }
  for (const l of lights()) {
    const [px, py] = t.toCanvas(l.position[0], l.position[1]);
    if (l.kind === "spot") {
      const [dx, dy] = t.toCanvas(l.position[0] + l.direction[0] * 0.4, l.position[1] + l.direction[1] * 0.4);
      g.strokeStyle = "#f0b44c";
      g.beginPath(); g.moveTo(px, py); g.lineTo(dx, dy); g.stroke();
    }
    g.fillStyle = isOn(l) ? toHex(l.color) : "#555";
    g.beginPath();
    g.arc(px, py, l.id === A.selected ? 9 : 7, 0, 2 * Math.PI);
    g.fill();
    g.strokeStyle = l.id === A.selected ? "#f0b44c" : "#000";
    g.lineWidth = 2;
    g.stroke();
    g.lineWidth = 1;
    g.fillStyle = "#ccc";
    g.fillText(l.id, px + 11, py + 4);
  }
}

let drag = null;
let dragTimer = null;
function canvasPoint(ev) {
  const c = $("plan");
  const r = c.getBoundingClientRect();
  return [((ev.clientX - r.left) * c.width) / r.width, ((ev.clientY - r.top) * c.height) / r.height];
}

$("plan").addEventListener("pointerdown", (ev) => {
  const [px, py] = canvasPoint(ev);
  const t = planTransform();
  let best = null, bestD = 14;
  for (const l of lights()) {
    const [lx, ly] = t.toCanvas(l.position[0], l.position[1]);
    const d = Math.hypot(lx - px, ly - py);
    if (d < bestD) { best = l; bestD = d; }
  }
  if (!best) return;
  A.selected = best.id;
  drag = { id: best.id, z: best.position[2] };
  $("plan").setPointerCapture(ev.pointerId);
  renderState();
});

function sendDrag(final) {
  if (!drag || !drag.pos) return;
  const pos = [drag.pos[0], drag.pos[1], drag.z];
  edit([{ op: "update_light", id: drag.id, set: { position: pos.map((v) => +v.toFixed(3)) } }]);
  if (final) drag = null;
}

$("plan").addEventListener("pointermove", (ev) => {
  if (!drag) return;
  const [px, py] = canvasPoint(ev);
  drag.pos = planTransform().toWorld(px, py);
  const l = light(drag.id);
  if (l) { l.position = [drag.pos[0], drag.pos[1], drag.z]; drawPlan(); }
  if (!dragTimer) dragTimer = setTimeout(() => { dragTimer = null; sendDrag(false); }, 100);
});

$("plan").addEventListener("pointerup", () => {
  clearTimeout(dragTimer);
  dragTimer = null;
  sendDrag(true);
  drag = null;
});

// -- sessions and previews ---------------------------------------------------------------------

function renderSessions() {
  const ul = $("sessions");
  ul.textContent = "";
  const sel = $("source");
  const keep = sel.value;
  sel.length = 1;
  for (const s of A.sessions) {
    const li = document.createElement("li");
    li.textContent = `${s.id} · ${s.role} · ${s.views.join("+")} · in ${s.frames_in} out ${s.frames_out} dropped ${s.dropped}`;
    ul.append(li);
    for (const v of s.views) {
      const o = document.createElement("option");
      o.value = `${s.id}:${v}`;
      o.textContent = `${s.role} ${s.id.slice(0, 6)} ${v}`;
      sel.append(o);
    }
  }
  sel.value = [...sel.options].some((o) => o.value === keep) ? keep : "observer";
}

async function refreshPreview() {
  if (A.previewBusy) return;
  A.previewBusy = true;
  try {
    const source = $("source").value, mode = $("mode").value;
    const r = await fetch(`/api/preview?source=${encodeURIComponent(source)}&mode=${mode}`, { headers: headers() });
    if (r.ok) {
      const url = URL.createObjectURL(await r.blob());
      const img = $("preview-img");
      const old = img.src;
      img.src = url;
      img.dataset.version = r.headers.get("X-Andon-State-Version") || "";
      if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      if (mode === "falsecolor") showScale(parseFloat(r.headers.get("X-Andon-Lux-Min")), parseFloat(r.headers.get("X-Andon-Lux-Max")));
      else $("scalebar").hidden = true;
    }
  } catch (e) {
    /* the next tick retries */
  } finally {
    A.previewBusy = false;
  }
}

async function showScale(lo, hi) {
  if (!A.colours) A.colours = (await (await fetch("/api/falsecolor/scale", { headers: headers() })).json()).colours;
  $("scalebar-ramp").style.background = `linear-gradient(to top, ${A.colours.join(",")})`;
  const ticks = $("scalebar-ticks");
  ticks.textContent = "";
  const n = 5;
  for (let i = 0; i < n; i++) {
    const lux = lo * Math.pow(hi / lo, i / (n - 1));
    const s = document.createElement("span");
    s.style.bottom = `${(100 * i) / (n - 1)}%`;
    s.textContent = `${lux >= 100 ? lux.toFixed(0) : lux.toPrecision(2)} lx`;
    ticks.append(s);
  }
  $("scalebar").hidden = false;
}

$("preview-img").addEventListener("click", async (ev) => {
  const img = ev.currentTarget;
  const x = ev.offsetX / img.clientWidth, y = ev.offsetY / img.clientHeight;
  try {
    const r = await api("POST", "/api/probe", { source: $("source").value, x: Math.min(1, Math.max(0, x)), y: Math.min(1, Math.max(0, y)) });
    A.lastProbe = await r.json();
    renderProbe(A.lastProbe);
  } catch (e) {
    showError(e.message);
  }
});

function fmt(lux) { return lux >= 100 ? lux.toFixed(0) : lux.toFixed(1); }

function renderProbe(p) {
  const rows = [["total", p.total], ["real (after tone)", p.real]];
  for (const l of p.lights) rows.push([`light ${l.id}`, l]);
  for (const b of p.baked) rows.push([`baked ${b.id}`, b]);
  const where = p.point ? `(${p.point.map((v) => v.toFixed(2)).join(", ")}) m · ${p.layer} · ${p.material}` : "no surface here";
  let html = `<p class="muted">${where}</p><table>`;
  for (const [name, v] of rows) {
    html += `<tr data-row="${name}"><td>${name}</td><td class="num">${fmt(v.lux)} lx</td><td class="muted">[${v.rgb.map(fmt).join(", ")}]</td></tr>`;
  }
  $("probe").innerHTML = html + "</table>";
}

let previewTimer = null;
function schedulePreview() {
  clearTimeout(previewTimer);
  const fps = Math.max(0.5, Math.min(10, number("fps") || 3));
  previewTimer = setTimeout(async () => { await refreshPreview(); schedulePreview(); }, 1000 / fps);
}

$("token-save").addEventListener("click", () => {
  localStorage.andonToken = $("token").value;
  $("token-box").hidden = true;
  if (A.ws) A.ws.close();
});

connect();
schedulePreview();
