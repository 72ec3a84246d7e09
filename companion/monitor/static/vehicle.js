// The vehicle page: motor tiles, the statistics' plots, the event log, the last known status.
"use strict";

const vehicleId = decodeURIComponent(location.pathname.split("/").pop());
const history = {}; // motor -> {channels, thresholds, samples}
// Read by the browser tests: what each motor's plot draws (each sample the interval's max).
window.monitorPlots = history;
let windowS = 60;
let lastMotorTimes = {};
document.getElementById("title").textContent = vehicleId;
document.title = "companion monitor: " + vehicleId;

// One motor: its state (the vehicle's "disarmed" or "landed" once it is down, for a motor
// that is merely stopped), measured against predicted, and each watched statistic now, its
// largest since the previous payload (the interval's extreme: docs/mqtt.md) and threshold.
// Two tables, each with short headers, so that no column is clipped from 1,280 px up.
function motorTile(m) {
  const shown = m.shown || m.state;
  const t = el("div", { class: "mtile " + shown, "data-motor": m.motor, "data-state": m.state,
    "data-shown": shown });
  t.append(el("h3", {}, "motor " + m.motor, el("span", { class: "state" },
    shown + (m.reason && shown === m.state ? " (" + m.reason + ")" : ""))));
  const cell = (text, cls) => el("td", cls ? { class: cls } : {}, text);
  const q = el("table", { class: "quantities" });
  const qrow = (k, a, b, head) => q.append(el("tr", head ? { class: "head" } : {},
    cell(k), cell(a, "n"), cell(b, "n")));
  qrow("", "measured", "predicted", true);
  qrow("throttle", fmt(m.throttle, 2), "");
  qrow("rpm", fmt(m.rpm), fmt(m.rpm_predicted));
  qrow("power W", fmt(m.power_w, 1), fmt(m.power_predicted_w, 1));
  t.append(q);
  const st = el("table", { class: "stats" });
  st.append(el("tr", { class: "head" }, cell("statistic"), cell("now", "n"), cell("max", "n"),
    cell("thr", "n")));
  for (const s of m.stats || []) {
    const top = s.max === undefined ? s.value : s.max;
    const over = s.max_over === undefined ? s.over : s.max_over;
    st.append(el("tr", over ? { class: "over", "data-channel": s.channel } :
      { "data-channel": s.channel }, cell(s.channel, "ch"), cell(fmt(s.value, 3), "n"),
    cell(fmt(top, 3), "n"), cell(fmt(s.threshold, 3), "n")));
  }
  t.append(st);
  return t;
}

function plotTile(motor) {
  let box = document.getElementById("plot-" + motor);
  if (!box) {
    box = el("div", { class: "mtile plot", id: "plot-" + motor });
    box.append(el("h3", {}, "motor " + motor), el("canvas"), el("div", { class: "legend" }));
    document.getElementById("plots").append(box);
  }
  return box;
}

function renderEvents(events) {
  const body = document.querySelector("#events tbody");
  const rows = events.slice().reverse().map((e) => el("tr", { class: e.severity,
    "data-schema": e.schema }, el("td", {}, clock(e.t)), el("td", {}, e.severity),
    el("td", {}, e.message)));
  body.replaceChildren(...(rows.length ? rows : [el("tr", {}, el("td", { colspan: 3, class: "empty" }, "no event yet"))]));
}

function renderStatus(v) {
  const dl = document.getElementById("status");
  const s = v.status;
  if (!s) { dl.replaceChildren(el("dd", { class: "empty" }, "none yet")); return; }
  const vs = s.vehicle_state, h = s.health;
  const items = [
    ["received", v.status_age_s === null ? "-" : fmt(v.status_age_s, 1) + " s ago (" + s.time + ")"],
    ["service", s.version + ", policy " + s.policy + (s.dry_run ? " (dry run)" : "")],
    ["vehicle", (vs.armed ? "armed" : vs.armed === false ? "disarmed" : "armed ?") + ", " +
      (vs.in_air ? "in air" : "on ground?") + ", mode " + (vs.mode || "-") + ", " +
      fmt(vs.height_m, 1) + " m" + (vs.stale ? " (stale)" : "")],
    ["motors", v.motors.map((m) => m.motor + ": " + (m.shown || m.state)).join(", ")],
    ["latched action", s.latched_action ? s.latched_action.kind +
      (s.latched_action.acknowledged ? " (acknowledged)" : "") : "none"],
    ["health", "loop lag " + fmt(h.loop_lag_ms, 1) + " ms, CPU " + fmt(h.cpu_percent, 1) +
      " %, RSS " + fmt(h.rss_mb) + " MiB, drops " + h.queue_drops + ", internal errors " + h.internal_errors],
  ];
  dl.replaceChildren(...items.flatMap(([k, val]) => [el("dt", {}, k), el("dd", {}, val)]));
}

function render(frame) {
  showBroker(frame.broker, false);
  const v = frame.vehicle;
  if (!v) {
    document.getElementById("summary").textContent = "vehicle " + vehicleId + " not seen (yet)";
    return;
  }
  windowS = v.history_s;
  const off = document.getElementById("offline");
  if (v.link !== "online") {
    off.textContent = vehicleId + " is " + v.link.toUpperCase() + ": showing its last known status";
    off.className = "banner show";
  } else { off.className = "banner"; }
  off.dataset.link = v.link;
  showAlert(alarmLines(v));
  document.getElementById("summary").textContent = v.link + " · " +
    (v.armed ? "armed" : v.armed === false ? "disarmed" : "armed ?") + " · policy " + (v.policy || "-") +
    " · " + v.rejected + " bad payloads from it · " + frame.rejected + " rejected in all";
  const grid = document.getElementById("motors");
  grid.replaceChildren(...v.motors.map(motorTile));
  for (const [motor, h] of Object.entries(v.history)) {
    let mine = history[motor];
    if (!mine || (h.samples.length && mine.samples.length &&
        h.samples[0][0] < mine.samples[mine.samples.length - 1][0])) {
      mine = history[motor] = { channels: h.channels, thresholds: h.thresholds, samples: [] };
    }
    mine.channels = h.channels; mine.thresholds = h.thresholds;
    mine.samples.push(...h.samples);
    const tEnd = mine.samples.length ? mine.samples[mine.samples.length - 1][0] : 0;
    while (mine.samples.length && mine.samples[0][0] < tEnd - windowS) mine.samples.shift();
    const box = plotTile(motor);
    drawPlot(box.querySelector("canvas"), mine, windowS);
    const last = mine.samples.length ? mine.samples[mine.samples.length - 1][1] : [];
    box.querySelector(".legend").replaceChildren(...mine.channels.map((c, k) => {
      const s = el("span", {}, c + " " + fmt(last[k], 3) + " / " + fmt(mine.thresholds[k], 3));
      // through the CSSOM: the page's CSP refuses style attributes
      s.style.setProperty("--c", PLOT_COLOURS[k % PLOT_COLOURS.length]);
      return s;
    }));
  }
  renderEvents(v.events);
  renderStatus(v);
  for (const [motor, p] of Object.entries(v.motor_payloads)) {
    if (lastMotorTimes[motor] !== p.time) { lastMotorTimes[motor] = p.time; noteLatency(p.time); }
  }
}

openStream("/api/stream/" + encodeURIComponent(vehicleId), render);
