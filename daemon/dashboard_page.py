"""The one page of ``slopemap dashboard``: inline CSS and JS, nothing loaded from elsewhere.

The script fetches ``state.json`` about once a second and rebuilds each site's card with
``createElement`` and ``textContent`` only (never ``innerHTML``), so a site name or a message from zenoh
is always shown as text, whatever it holds. The server's Content-Security-Policy allows only this
page's own script (by nonce) and its own origin for data and pictures, a second wall behind that.
"""

from __future__ import annotations

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>slopemap fleet</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
body { font: 14px/1.4 system-ui, sans-serif; margin: 0; background: #f3f4f6; color: #111; }
header { background: #1f2937; color: #fff; padding: 8px 16px; display: flex; gap: 16px; align-items: baseline; }
header h1 { font-size: 18px; margin: 0; }
#status { color: #cbd5e1; }
#sites { display: grid; grid-template-columns: repeat(auto-fill, minmax(420px, 1fr)); gap: 12px; padding: 12px; }
.site { background: #fff; border-radius: 6px; padding: 10px 14px; box-shadow: 0 1px 3px #0002; }
.site h2 { font-size: 16px; margin: 0 0 6px; display: flex; gap: 8px; align-items: center; }
.badge { font-size: 12px; padding: 1px 8px; border-radius: 10px; color: #fff; }
.alive { background: #15803d; } .gone { background: #b91c1c; } .waiting { background: #6b7280; }
dl { display: grid; grid-template-columns: 8em 1fr; margin: 4px 0; gap: 2px 8px; }
dt { color: #555; } dd { margin: 0; }
table { border-collapse: collapse; width: 100%; font-size: 13px; }
td, th { text-align: left; padding: 1px 6px 1px 0; vertical-align: top; }
.bar { background: #e5e7eb; height: 6px; border-radius: 3px; width: 80px; display: inline-block; }
.bar > span { background: #2563eb; height: 6px; border-radius: 3px; display: block; }
.pictures { display: flex; gap: 8px; flex-wrap: wrap; margin-top: 6px; }
.pictures figure { margin: 0; } .pictures img { max-width: 190px; max-height: 190px; border: 1px solid #ccc; }
.pictures figcaption { font-size: 12px; color: #555; }
.warn { color: #b45309; } .bad { color: #b91c1c; }
td.reason, .summary, .name { overflow-wrap: anywhere; }
</style></head>
<body><header><h1>slopemap fleet</h1><span id="status">connecting…</span></header>
<main id="sites"></main>
<script nonce="__NONCE__">
"use strict";
function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined && text !== null) e.textContent = String(text);
  return e;
}
function num(v, digits) { return (typeof v === "number") ? v.toFixed(digits) : "?"; }
function ago(s) { return (typeof s === "number") ? s.toFixed(1) + " s ago" : ""; }
function row(dl, name, value, cls) {
  dl.appendChild(el("dt", "", name));
  const dd = el("dd", cls || "", value);
  dd.dataset.field = name;
  dl.appendChild(dd);
}
function liveness(site) {
  if (site.alive === null) return el("span", "badge waiting", "waiting");
  return el("span", "badge " + (site.alive ? "alive" : "gone"),
            (site.alive ? "alive " : "gone ") + site.alive_for);
}
function healthText(h) {
  if (!h) return "-";
  const parts = [];
  if (typeof h.uptime_s === "number") parts.push("up " + Math.round(h.uptime_s) + " s");
  if (typeof h.disk_free_mib === "number") parts.push("disk " + Math.round(h.disk_free_mib) + " MiB free");
  if (h.imu) parts.push("imu " + (h.imu.imu_connected ? "connected" : "NOT CONNECTED") + " " + num(h.imu_rate_hz, 1) + " Hz");
  if (h.recorder) parts.push("rec " + (h.recorder.messages || 0) + " msgs, " + (h.recorder.dropped || 0) + " dropped"
                             + (h.recorder.error ? ", ERROR " + h.recorder.error : ""));
  if (h.uav) parts.push("mavlink " + (h.uav.link_up ? "up" : "DOWN"));
  if (h.jobs && typeof h.jobs === "object") parts.push("jobs " + Object.entries(h.jobs).map(kv => kv.join(" ")).join(", "));
  return parts.join(" · ") + "  (" + ago(h.age_s) + ")";
}
function attitudeText(a) {
  if (!a) return "-";
  return "roll " + num(a.roll_deg, 2) + "°  pitch " + num(a.pitch_deg, 2) + "°  yaw " + num(a.yaw_deg, 1) + "°  "
    + (a.stationary ? "still" : "moving") + "  (" + ago(a.age_s) + ")";
}
function uavText(u) {
  const parts = [u.link_up === false ? "LINK LOST" : "link up", u.armed ? "ARMED" : "disarmed"];
  if (u.landed_state) parts.push(String(u.landed_state));
  if (typeof u.rel_alt_m === "number") parts.push("alt " + u.rel_alt_m.toFixed(1) + " m");
  if (u.flight && typeof u.flight === "object") parts.push("flight " + u.flight.id + " " + u.flight.state);
  return parts.join(" · ") + "  (" + ago(u.age_s) + ")";
}
function flightsTable(flights) {
  const t = el("table", "flights");
  const head = el("tr");
  ["flight", "state", "photos", "progress", ""].forEach(h => head.appendChild(el("th", "", h)));
  t.appendChild(head);
  flights.forEach(f => {
    const tr = el("tr");
    tr.dataset.flight = f.id;
    tr.appendChild(el("td", "", f.id));
    tr.appendChild(el("td", "state " + (["failed", "degraded"].includes(f.state) ? "bad" : ""), f.state));
    tr.appendChild(el("td", "", f.photos));
    const td = el("td");
    if (typeof f.percent === "number") {
      const bar = el("span", "bar"), fill = el("span");
      fill.style.width = Math.max(0, Math.min(100, f.percent)) + "%";
      bar.appendChild(fill); td.appendChild(bar);
      td.appendChild(el("span", "", " " + f.percent.toFixed(0) + "% " + (f.stage || "")));
    }
    tr.appendChild(td);
    tr.appendChild(el("td", "reason", f.reason || ""));
    t.appendChild(tr);
    if (f.preview) {
      const pr = el("tr", "preview"), td2 = el("td", "preview", f.preview);
      td2.colSpan = 5; pr.dataset.flight = f.id; pr.appendChild(td2); t.appendChild(pr);
    }
    if (f.change) {
      const cr = el("tr", "change"), td3 = el("td", "change", f.change);
      td3.colSpan = 5; cr.dataset.flight = f.id; cr.appendChild(td3); t.appendChild(cr);
    }
  });
  return t;
}
const pictures = new Map();  // url -> <img>, kept across refreshes so a picture loads once
function picture(p) {
  let img = pictures.get(p.url);
  if (!img) { img = el("img"); img.src = p.url; img.alt = p.name; pictures.set(p.url, img); }
  return img;
}
function resultBlock(r) {
  const box = el("div", "result");
  box.appendChild(el("h3", "", "last result: " + r.flight));
  box.appendChild(el("div", "summary", r.summary.map(kv => kv[0] + " " + kv[1]).join(" · ") || "(no summary)"));
  const pics = el("div", "pictures");
  r.pictures.forEach(p => {
    const fig = el("figure");
    if (p.url) fig.appendChild(picture(p));
    else fig.appendChild(el("span", "warn", p.problem || "fetching…"));
    fig.appendChild(el("figcaption", "", p.name));
    pics.appendChild(fig);
  });
  box.appendChild(pics);
  return box;
}
function card(site) {
  const c = el("section", "site");
  c.dataset.site = site.name;
  const h = el("h2");
  h.appendChild(el("span", "name", site.name));
  h.appendChild(liveness(site));
  c.appendChild(h);
  const dl = el("dl");
  row(dl, "health", healthText(site.health));
  row(dl, "machine", attitudeText(site.attitude));
  if (!site.uavs.length) row(dl, "uav", "-");
  site.uavs.forEach(u => row(dl, "uav " + u.system_id, uavText(u)));
  if (site.missed || site.bad_payloads) row(dl, "zenoh", "missed " + site.missed + ", unreadable " + site.bad_payloads, "warn");
  c.appendChild(dl);
  if (site.flights.length) c.appendChild(flightsTable(site.flights));
  if (site.result) c.appendChild(resultBlock(site.result));
  return c;
}
let failures = 0;
async function refresh() {
  try {
    const r = await fetch("state.json", {cache: "no-store"});
    if (!r.ok) throw new Error("HTTP " + r.status);
    const state = await r.json();
    const main = document.getElementById("sites");
    main.replaceChildren(...state.sites.map(card));
    document.getElementById("status").textContent = state.sites.length + " site(s) · updated " + state.time;
    document.body.dataset.updates = String((Number(document.body.dataset.updates) || 0) + 1);
    failures = 0;
  } catch (e) {
    failures += 1;
    document.getElementById("status").textContent = "dashboard unreachable (" + e.message + "), retrying";
  }
  setTimeout(refresh, Math.min(10000, 1000 * (1 + failures)));
}
refresh();
</script></body></html>
"""


def page(nonce: str) -> bytes:
    """The page with the script's nonce (the Content-Security-Policy names the same one)."""
    return PAGE.replace("__NONCE__", nonce).encode("utf-8")
