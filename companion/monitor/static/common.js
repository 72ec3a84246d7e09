// companion monitor: what both pages share. Plain browser JavaScript, no library, no build.
"use strict";

// Read by the browser tests and the benchmark: frames received, and per new motor payload the
// time from its build on the vehicle (its "time" field) to the page showing it (ms).
window.monitorStats = { frames: 0, latencies: [], lastFrameAt: 0, connected: false };

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function fmt(x, digits) {
  return x === null || x === undefined ? "-" : Number(x).toFixed(digits === undefined ? 0 : digits);
}

// An event's time as a person reads it (render.clock in the terminal view): UTC HH:MM:SS.ss
// for wall-clock (Unix) times, "12.34 s" for a flight's own clock (the demo, a replay).
function clock(t) {
  if (typeof t !== "number" || !Number.isFinite(t)) return "-";
  if (t >= 1e9) return new Date(t * 1000).toISOString().slice(11, 22);
  return t.toFixed(2) + " s";
}

function noteLatency(timeText) {
  const ms = Date.now() - Date.parse(timeText);
  if (Number.isFinite(ms)) {
    const l = window.monitorStats.latencies;
    l.push(ms);
    if (l.length > 20000) l.splice(0, l.length - 20000);
  }
}

// The broker's state, and the monitor's own (the page lost its stream).
function showBroker(broker, monitorDown) {
  const b = document.getElementById("broker");
  if (monitorDown) {
    b.textContent = "monitor unreachable: reconnecting…";
    b.className = "banner show down";
    b.dataset.state = "monitor_unreachable";
  } else if (!broker.connected) {
    b.textContent = "broker unreachable (" + (broker.url || "?") + "): " + broker.error +
      " — showing the last known state, reconnecting…";
    b.className = "banner show down";
    b.dataset.state = "broker_unreachable";
  } else {
    b.textContent = "";
    b.className = "banner";
    b.dataset.state = "connected";
  }
}

function showAlert(lines) {
  const a = document.getElementById("alert");
  a.textContent = lines.join("  •  ");
  a.className = lines.length ? "banner show" : "banner";
}

// Alarm lines of one vehicle summary: motors in fault, a latched action, a blind spell.
function alarmLines(v) {
  const out = [];
  if (v.not_monitoring) {
    out.push(v.vehicle + ": NOT MONITORING (" + v.not_monitoring.replace(/_/g, " ") + ")");
  }
  const faults = v.motors.filter((m) => m.state === "fault").map((m) => m.motor);
  if (faults.length) out.push(v.vehicle + ": FAULT motor " + faults.join(", "));
  if (v.latched_action) {
    out.push(v.vehicle + ": ACTION " + v.latched_action.kind +
      (v.latched_action.acknowledged ? " (acknowledged)" : " (not acknowledged)"));
  }
  return out;
}

// An EventSource that re-opens by itself (the browser retries); onFrame gets parsed frames.
function openStream(url, onFrame) {
  const source = new EventSource(url);
  source.onmessage = (msg) => {
    window.monitorStats.frames += 1;
    window.monitorStats.lastFrameAt = Date.now();
    window.monitorStats.connected = true;
    onFrame(JSON.parse(msg.data));
    document.getElementById("clock").textContent = new Date().toLocaleTimeString();
  };
  source.onerror = () => {
    window.monitorStats.connected = false;
    showBroker({}, true);
  };
  return source;
}
