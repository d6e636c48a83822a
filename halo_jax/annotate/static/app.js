// halo-jax annotate: keyboard-first answering of the five questions per frame.
// Every change is POSTed to the server at once; the server logs it before replying.
"use strict";

const QUESTIONS = ["left", "right", "decelerate", "accelerate", "danger"];
const KEY_TO_Q = { l: "left", r: "right", d: "decelerate", a: "accelerate", x: "danger" };
const SVG_NS = "http://www.w3.org/2000/svg";
const PICK_RADIUS_PX = 28;  // how close (screen px) a click must be to a trajectory

const app = {
  n: 0,
  frame: 0,
  data: null,              // the /api/frame response of the shown frame
  current: emptyAnswers(), // the answers shown (carried over from frame to frame)
  hover: null,
  queue: Promise.resolve(),
  busy: 0,
};
window.haloAnnotate = app;  // for tests and the curious

function emptyAnswers() {
  return { answers: { left: false, right: false, decelerate: false, accelerate: false, danger: false },
           corrective: null };
}

const $ = (id) => document.getElementById(id);

function message(text) { $("message").textContent = text || ""; }

function saveStatus(text, cls) {
  const el = $("save-status");
  el.textContent = text;
  el.className = "save-status " + (cls || "muted");
}

// The server's per-page token (see server.py): sent with every POST so that no other page, which
// cannot read this one, can write answers.
const TOKEN = (document.querySelector('meta[name="halo-annotate-token"]') || {}).content || "";
const POST_HEADERS = { "Content-Type": "application/json", "X-Halo-Token": TOKEN };

async function api(path, options) {
  const res = await fetch(path, options);
  let body = null;
  try { body = await res.json(); } catch (e) { body = null; }
  if (!res.ok) {
    const msg = body && body.error ? body.error : `${res.status} ${res.statusText}`;
    throw new Error(msg);
  }
  return body;
}

// Run tasks one after the other, so saves reach the server in the order keys were pressed.
function enqueue(task) {
  app.busy += 1;
  app.queue = app.queue.then(task).catch((err) => {
    saveStatus("error: " + err.message, "err");
  }).finally(() => { app.busy -= 1; });
  return app.queue;
}

function setProgress(p) {
  if (!p) return;
  $("progress-text").textContent = `${p.answered} / ${p.total} answered`;
  $("progress-fill").style.width = (p.total ? (100 * p.answered / p.total) : 0).toFixed(1) + "%";
  $("rate").textContent = `${p.frames_per_minute.toFixed(1)} frames/min`;
}

async function saveCurrent() {
  const frame = app.frame;
  const body = { frame, answers: Object.assign({}, app.current.answers),
                 corrective: app.current.answers.danger ? app.current.corrective : null };
  const res = await api("/api/answer", {
    method: "POST", headers: POST_HEADERS, body: JSON.stringify(body) });
  if (app.data && app.data.frame === frame) {
    app.data.answered = res.answered;
    app.data.answers = res.answers;
    app.data.corrective = res.corrective;
  }
  setProgress(res.progress);
  saveStatus(`saved frame ${frame}`, "ok");
  renderPanel();
  return res;
}

function sameAction(a, b) {
  return a && b && Math.abs(a[0] - b[0]) < 1e-4 && Math.abs(a[1] - b[1]) < 1e-4;
}

async function loadFrame(i) {
  i = Math.max(0, Math.min(app.n - 1, i));
  let url = `/api/frame/${i}`;
  // Unanswered frames show the carried answers; draw the carried corrective action too.
  const carry = app.current.answers.danger && app.current.corrective;
  if (carry) url += `?corrective=${app.current.corrective[0]},${app.current.corrective[1]}`;
  const data = await api(url);
  if (data.answered) {
    app.current = { answers: Object.assign({}, data.answers), corrective: data.corrective };
  }
  await showFrame(data);
}

async function showFrame(data) {
  const i = data.frame;
  app.frame = i;
  app.data = data;
  const img = $("frame-img");
  const src = `/api/image/${i}`;
  if (img.getAttribute("src") !== src) {
    await new Promise((resolve) => {
      img.onload = resolve; img.onerror = resolve;
      img.src = src;
    });
  }
  setProgress(data.progress);
  render();
}

function allowedByAnswers(k, ans) {
  // Grid index k: row-major, v outer, omega inner; the reference sits at the centre.
  const side = Math.round(Math.sqrt(app.data.grid.length));
  const c = (side - 1) / 2;
  const dv = Math.floor(k / side) - c, dw = (k % side) - c;
  if (dw > 0 && !ans.left) return false;
  if (dw < 0 && !ans.right) return false;
  if (dv < 0 && !ans.decelerate) return false;
  if (dv > 0 && !ans.accelerate) return false;
  return true;
}

function correctiveIndex() {
  if (!app.data || !app.current.corrective) return -1;
  return app.data.grid.findIndex((a) => sameAction(a, app.current.corrective));
}

function pointsAttr(run) { return run.map((p) => p[0] + "," + p[1]).join(" "); }

function addPolylines(svg, runs, cls, index) {
  for (const run of runs) {
    const el = document.createElementNS(SVG_NS, "polyline");
    el.setAttribute("points", pointsAttr(run));
    el.setAttribute("class", "traj " + cls);
    if (index !== undefined) el.dataset.index = String(index);
    svg.appendChild(el);
  }
}

function renderOverlay() {
  const svg = $("overlay");
  const d = app.data;
  const [h, w] = app.imageHW;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.replaceChildren();
  svg.classList.toggle("picking", !!app.current.answers.danger);
  const ref = d.reference_index;
  const ci = correctiveIndex();
  // Draw order: not allowed, allowed, reference, hover, corrective (on top).
  const order = [...d.trajectories.keys()].sort((a, b) => rank(a) - rank(b));
  function rank(k) {
    if (k === ci) return 5;
    if (k === app.hover) return 4;
    if (k === ref) return 3;
    return allowedByAnswers(k, app.current.answers) ? 2 : 1;
  }
  for (const k of order) {
    let cls = allowedByAnswers(k, app.current.answers) ? "ok" : "no";
    if (k === ref) cls = "ref";
    if (k === app.hover && app.current.answers.danger) cls += " hover";
    if (k === ci && app.current.answers.danger) cls = "corr";
    addPolylines(svg, d.trajectories[k], cls, k);
  }
  if (ci < 0 && app.current.answers.danger && app.current.corrective && d.corrective_trajectory
      && sameAction(d.corrective_drawn, app.current.corrective)) {
    addPolylines(svg, d.corrective_trajectory, "corr");
  }
}

function renderPanel() {
  const d = app.data;
  $("frame-no").textContent = String(app.frame);
  $("frame-total").textContent = String(app.n - 1);
  $("stamp").textContent = d.stamp.toFixed(3);
  $("rec-v").textContent = d.recorded[0].toFixed(2);
  $("rec-w").textContent = d.recorded[1].toFixed(2);
  const st = $("frame-status");
  st.textContent = d.answered ? "answered" : "not answered";
  st.className = "badge" + (d.answered ? " answered" : "");
  for (const li of document.querySelectorAll("#questions li")) {
    const on = !!app.current.answers[li.dataset.q];
    li.classList.toggle("yes", on);
    li.querySelector(".val").textContent = on ? "yes" : "no";
  }
  const box = $("corrective-box");
  box.classList.toggle("active", !!app.current.answers.danger);
  const c = app.current.corrective;
  $("corrective-text").textContent = app.current.answers.danger
    ? (c ? `v = ${c[0].toFixed(2)} m/s, \u03c9 = ${c[1].toFixed(2)} rad/s` : "none picked (click a trajectory)")
    : "none (no danger)";
}

function render() {
  if (!app.data) return;
  renderPanel();
  renderOverlay();
}

// ---- actions

function toggle(q) {
  app.current.answers[q] = !app.current.answers[q];
  if (q === "danger" && !app.current.answers.danger) app.current.corrective = null;
  if (q === "danger" && app.current.answers.danger) message("danger: click the corrective trajectory (or W/S/Q/E)");
  render();
  return enqueue(saveCurrent);
}

function setCorrective(k) {
  if (!app.current.answers.danger) {
    message("set danger (X) first, then pick the corrective action");
    return Promise.resolve();
  }
  app.current.corrective = app.data.grid[k].slice();
  message(`corrective action: grid #${k}`);
  render();
  return enqueue(saveCurrent);
}

function moveCorrective(dv, dw) {
  if (!app.current.answers.danger) { message("set danger (X) first"); return Promise.resolve(); }
  const side = Math.round(Math.sqrt(app.data.grid.length));
  let k = correctiveIndex();
  if (k < 0) k = app.data.reference_index;
  const r = Math.max(0, Math.min(side - 1, Math.floor(k / side) + dv));
  const c = Math.max(0, Math.min(side - 1, (k % side) + dw));
  return setCorrective(r * side + c);
}

function advance() {
  return enqueue(async () => {
    const frame = app.frame;
    const body = { frame, answers: Object.assign({}, app.current.answers),
                   corrective: app.current.answers.danger ? app.current.corrective : null };
    const res = await api("/api/advance", {
      method: "POST", headers: POST_HEADERS, body: JSON.stringify(body) });
    saveStatus(`saved frame ${frame}`, "ok");
    app.current = { answers: Object.assign({}, res.next.shown.answers), corrective: res.next.shown.corrective };
    await showFrame(res.next);
    if (res.at_end) message("last frame: saved");
  });
}

function back() { return enqueue(() => loadFrame(app.frame - 1)); }

function goTo(i) { return enqueue(() => loadFrame(i)); }

function nextUnanswered() {
  return enqueue(async () => {
    const res = await api(`/api/next_unanswered?after=${app.frame}`);
    if (res.frame === null) { message("every frame is answered"); return; }
    await loadFrame(res.frame);
  });
}

function openJump() {
  const box = $("jump-box"), input = $("jump-input");
  box.hidden = false;
  input.max = String(app.n - 1);
  input.value = String(app.frame);
  input.focus();
  input.select();
}

function closeJump() { $("jump-box").hidden = true; $("jump-input").blur(); }

// ---- input

function onKey(ev) {
  if (ev.target === $("jump-input")) {
    if (ev.key === "Enter") {
      ev.preventDefault();
      const i = parseInt($("jump-input").value, 10);
      closeJump();
      if (Number.isFinite(i)) goTo(i);
    } else if (ev.key === "Escape") { ev.preventDefault(); closeJump(); }
    return;
  }
  if (ev.ctrlKey || ev.metaKey || ev.altKey || !app.data) return;
  const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  if (KEY_TO_Q[key]) { ev.preventDefault(); toggle(KEY_TO_Q[key]); return; }
  switch (key) {
    case " ": case "ArrowRight": ev.preventDefault(); advance(); break;
    case "ArrowLeft": ev.preventDefault(); back(); break;
    case "g": ev.preventDefault(); openJump(); break;
    case "u": ev.preventDefault(); nextUnanswered(); break;
    case "w": ev.preventDefault(); moveCorrective(+1, 0); break;
    case "s": ev.preventDefault(); moveCorrective(-1, 0); break;
    case "q": ev.preventDefault(); moveCorrective(0, +1); break;
    case "e": ev.preventDefault(); moveCorrective(0, -1); break;
    case "c":
      ev.preventDefault();
      if (app.current.corrective) { app.current.corrective = null; render(); enqueue(saveCurrent); }
      break;
    default: break;
  }
}

function svgPoint(ev) {
  const svg = $("overlay");
  const pt = svg.createSVGPoint();
  pt.x = ev.clientX; pt.y = ev.clientY;
  return pt.matrixTransform(svg.getScreenCTM().inverse());
}

function segDist(p, a, b) {
  const vx = b[0] - a[0], vy = b[1] - a[1];
  const len2 = vx * vx + vy * vy;
  let t = len2 > 0 ? ((p.x - a[0]) * vx + (p.y - a[1]) * vy) / len2 : 0;
  t = Math.max(0, Math.min(1, t));
  const dx = a[0] + t * vx - p.x, dy = a[1] + t * vy - p.y;
  return Math.sqrt(dx * dx + dy * dy);
}

// The trajectory nearest to a pointer event (within PICK_RADIUS_PX on screen), or -1.
function nearestTrajectory(ev) {
  if (!app.data) return -1;
  const p = svgPoint(ev);
  const svg = $("overlay");
  const scale = app.imageHW[1] / svg.getBoundingClientRect().width;  // image px per screen px
  let best = -1, bestD = PICK_RADIUS_PX * scale;
  app.data.trajectories.forEach((runs, k) => {
    for (const run of runs) {
      for (let j = 0; j + 1 < run.length; j++) {
        const dd = segDist(p, run[j], run[j + 1]);
        if (dd < bestD) { bestD = dd; best = k; }
      }
    }
  });
  return best;
}

function onClick(ev) {
  const k = nearestTrajectory(ev);
  if (k >= 0) setCorrective(k);
}

function onMove(ev) {
  if (!app.current.answers.danger) { if (app.hover !== null) { app.hover = null; renderOverlay(); } return; }
  const k = nearestTrajectory(ev);
  const h = k >= 0 ? k : null;
  if (h !== app.hover) { app.hover = h; renderOverlay(); }
}

async function init() {
  const st = await api("/api/state");
  app.n = st.num_frames;
  app.imageHW = st.image_hw;
  $("episode").textContent = st.episode;
  $("camera").textContent = `camera: ${st.camera}` + (st.camera_note ? ` (${st.camera_note})` : "");
  setProgress(st.progress);
  let start = st.progress.first_unanswered;
  if (start === null || start === undefined) { start = 0; message("every frame is answered"); }
  // Resuming after the last answered frame: carry its answers, as if we had just advanced.
  if (start > 0) {
    const prev = await api(`/api/frame/${start - 1}`);
    if (prev.answered) app.current = { answers: Object.assign({}, prev.answers), corrective: prev.corrective };
  }
  document.addEventListener("keydown", onKey);
  $("overlay").addEventListener("click", onClick);
  $("overlay").addEventListener("mousemove", onMove);
  for (const li of document.querySelectorAll("#questions li")) {
    li.addEventListener("click", () => toggle(li.dataset.q));
  }
  await enqueue(() => loadFrame(start));
  document.body.dataset.ready = "1";
}

init().catch((err) => { message("could not load: " + err.message); });
