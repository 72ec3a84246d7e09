// The fleet page: a tile per vehicle, from /api/stream.
"use strict";

const lastShown = new Map(); // vehicle -> latest motor payload time shown

function tile(v) {
  const t = el("a", { href: "/vehicle/" + encodeURIComponent(v.vehicle),
    class: "tile link-" + v.link + (v.alarm ? " alarm" : ""), "data-vehicle": v.vehicle,
    "data-link": v.link });
  t.append(el("h2", {}, v.vehicle, el("span", { class: "link " + v.link }, v.link)));
  const armed = v.armed === null || v.armed === undefined ? "armed ?" : (v.armed ? "armed" : "disarmed");
  t.append(el("div", { class: "meta" }, armed + " · " + (v.mode || "-") + " · policy " +
    (v.policy || "-") + (v.dry_run ? " (dry run)" : "") +
    (v.rejected ? " · " + v.rejected + " bad payloads" : "")));
  const ms = el("div", { class: "motors" });
  for (const m of v.motors) {
    const shown = m.shown || m.state; // "disarmed"/"landed" for a stopped motor once down
    ms.append(el("div", { class: "m " + shown, "data-motor": m.motor, "data-state": m.state,
      "data-shown": shown, title: m.state + (m.reason ? " (" + m.reason + ")" : "") },
    m.motor + " " + shown));
  }
  t.append(ms);
  const last = v.events.length ? v.events[v.events.length - 1] : null;
  t.append(el("div", { class: "last " + (last ? last.severity : "") },
    last ? last.message : "no event"));
  return t;
}

function render(fleet) {
  showBroker(fleet.broker, false);
  const grid = document.getElementById("fleet");
  const tiles = fleet.vehicles.map(tile);
  grid.replaceChildren(...(tiles.length ? tiles : [el("p", { class: "empty" }, "no vehicle seen yet")]));
  showAlert(fleet.vehicles.flatMap(alarmLines));
  document.getElementById("counts").textContent = fleet.vehicles.length + " vehicles · " +
    fleet.accepted + " messages · " + fleet.rejected + " rejected" +
    (fleet.rejected ? " " + JSON.stringify(fleet.rejections) : "");
  // after the DOM holds the new tiles: message-to-screen latency of each new motor payload
  for (const v of fleet.vehicles) {
    if (v.latest_motor_time && lastShown.get(v.vehicle) !== v.latest_motor_time) {
      lastShown.set(v.vehicle, v.latest_motor_time);
      noteLatency(v.latest_motor_time);
    }
  }
}

openStream("/api/stream", (frame) => render(frame.fleet));
