// The console's side panel: context, selected markers, reconstruction quality
// (head RMS, the per-region map), health counters and the 30 s plot. Plain
// DOM and a 2-D canvas; app.js feeds it the decoded messages.

const PLOT_SECONDS = 30;
const SAMPLE_S = 0.25; // one plot sample per health refresh of the server
const REGION_FULL_SCALE_MM = 10; // a region bar is full at 10 mm from rest
const HEAD_RMS_WARN_MM = 1.0; // above this the head fit is suspect (a marker slipped or swapped)
const PALETTE = ["#e44", "#f90", "#c6f", "#4cc", "#ccc", "#f6a", "#9c6", "#69f", "#fd5", "#a86",
  "#6fc", "#f5f"];
// The loss counters plotted as events per second (ServerStats', as on the status line);
// a gap's frames are in frames_missing, and a wrap of the frame counter is no loss.
const EVENTS = ["corrupt", "outages", "kernel_drops", "frames_missing", "rejected_senders",
  "processing_errors", "seq_repeat", "seq_out_of_order", "seq_reset"];
const $ = (id) => document.getElementById(id);

function fillTable(table, rows) {
  table.innerHTML = "";
  for (const [key, label, value, title] of rows) {
    const row = table.insertRow();
    row.dataset.key = key;
    row.insertCell().textContent = label;
    const cell = row.insertCell();
    cell.textContent = value ?? "";
    cell.dataset.key = key;
    if (title) cell.title = title;
  }
}

// A file's name without its folders, the URL scheme kept (the whole path is the
// cell's tooltip): replay:///data/s1/take3.log -> replay://take3.log.
function baseName(path) {
  const [, scheme = "", rest] = path.match(/^(\w+:\/\/)?(.*)$/s);
  return scheme + rest.slice(rest.lastIndexOf("/") + 1);
}

// The health values' names as the operator reads them ("seq": the frame counter's
// events, as on the status line).
function healthLabel(name) {
  if (name.startsWith("dropped:")) return `dropped by ${name.slice(8)}`;
  return name.replace("latency_", "latency ").replace(/^seq_/, "seq ")
    .replace(/_us$/, "").replace(/_/g, " ");
}

// ------------------------------------------------------------------ context
export function showInfo(info) {
  const c = info.context || {};
  const trial = c.annotation ? `${c.annotation} (#${c.annotations})` : "(none)";
  const sources = c.sources || [];
  fillTable($("context"), [
    ["model", "model", c.model_id],
    ["layout", "layout", c.layout],
    ["recording", "recording", c.recording ? baseName(c.recording) : "(none)", c.recording],
    ["sources", "source", sources.map(baseName).join(", ") || "-", sources.join("\n")],
    ["annotation", "trial", trial],
  ]);
  $("source-state").textContent = c.source_state || "-";
  const names = (c.selected_indices || []).map((i) => c.marker_names[i]);
  const list = $("markers");
  if (list.dataset.names !== names.join(",")) { // an INFO re-sent for a new annotation keeps them
    list.dataset.names = names.join(",");
    list.innerHTML = "";
    $("regions").innerHTML = "";
    names.forEach((name, j) => {
      const li = document.createElement("li");
      li.dataset.marker = name;
      li.dataset.state = "measured";
      li.textContent = name;
      list.appendChild(li);
      const row = $("regions").insertRow();
      row.dataset.region = String(j);
      row.insertCell().textContent = name;
      const bar = document.createElement("div");
      bar.className = "bar";
      row.insertCell().appendChild(bar);
      const value = row.insertCell();
      value.className = "v";
    });
  }
  const health = $("health");
  if (health.dataset.names !== info.health_names.join(",")) {
    health.dataset.names = info.health_names.join(",");
    const shown = info.health_names.filter((name) => name !== "server_time_s");
    fillTable(health, shown.map((name) => [name, healthLabel(name), "-"]));
    for (const cell of health.querySelectorAll("td[data-key]")) cell.className = "v";
    legend(info.health_names);
  }
}

// ------------------------------------------------------------------ frame
export function showFrame(f, states) {
  $("head-rms").textContent = Number.isFinite(f.headRms) ? `${f.headRms.toFixed(2)} mm` : "-";
  $("head-rms").dataset.warn = f.headRms > HEAD_RMS_WARN_MM ? "yes" : "no";
  const items = $("markers").children;
  const rows = $("regions").rows;
  for (let j = 0; j < f.states.length; j++) {
    if (items[j]) items[j].dataset.state = states[f.states[j]] || "?";
    if (!rows[j]) continue;
    // Region j's value: its driver marker's displacement from rest (OSC's /face/regions).
    const d = Math.hypot(f.regions[3 * j], f.regions[3 * j + 1], f.regions[3 * j + 2]);
    const cells = rows[j].cells;
    rows[j].dataset.mm = Number.isFinite(d) ? d.toFixed(2) : "";
    rows[j].dataset.state = states[f.states[j]] || "?";
    cells[1].firstChild.style.width = `${Math.min(100, (100 * d) / REGION_FULL_SCALE_MM) || 0}%`;
    cells[2].textContent = Number.isFinite(d) ? `${d.toFixed(1)} mm` : "-";
  }
}

// ------------------------------------------------------------------ health
const history = [];
let shownNames = null; // the names the health cells were last written for

function formatValue(name, value) {
  if (!Number.isFinite(value)) return "-";
  return name.endsWith("_us") ? `${(value / 1000).toFixed(2)} ms` : String(value);
}

export function showHealth(names, health) {
  const now = performance.now() / 1000;
  const last = history[history.length - 1];
  const values = {};
  names.forEach((name, i) => { values[name] = health[i]; });
  // One sample per refresh of the server's values (every frame repeats them until
  // the next): the cells and the plot change only then. Rates use the server's
  // clock (read with the counters, so no network jitter), ours when it is not given.
  const serverT = values.server_time_s;
  const fresh = Number.isFinite(serverT) ? !last || last.rateT !== serverT
    : !last || now - last.t >= SAMPLE_S * 0.9;
  if (!fresh && names === shownNames) return;
  shownNames = names; // a new INFO's table gets its values at once
  names.forEach((name, i) => {
    const cell = document.querySelector(`#health td[data-key="${CSS.escape(name)}"]`);
    if (cell && i < health.length) cell.textContent = formatValue(name, health[i]);
  });
  if (!fresh) return;
  history.push({ t: now, rateT: Number.isFinite(serverT) ? serverT : now, values });
  while (history.length && now - history[0].t > PLOT_SECONDS + 1) history.shift();
}

// Three bands: frame rates (Hz), OSC latency (ms), events per second (the loss
// counters: corrupt packets, source outages, kernel drops, frames missing, ...,
// drops per sink). Each band scales to
// its largest value in the window, written at its top left.
function bands(names) {
  const events = [...EVENTS.filter((n) => names.includes(n)),
    ...names.filter((n) => n.startsWith("dropped:"))];
  return [
    { unit: "frames/s", rate: true, floor: 1, series: [["frames_in", "#6c6"], ["frames_out", "#69f"]] },
    { unit: "ms", rate: false, scale: 1e-3, floor: 0.1,
      series: [["latency_p50_us", "#9cf"], ["latency_p99_us", "#fc3"]] },
    { unit: "events/s", rate: true, floor: 1, series: events.map((n, i) => [n, PALETTE[i % PALETTE.length]]) },
  ];
}

function legend(names) {
  const box = $("plot-legend");
  box.innerHTML = "";
  for (const band of bands(names)) {
    for (const [name, colour] of band.series) {
      const item = document.createElement("span");
      item.dataset.series = name;
      item.innerHTML = `<i style="background:${colour}"></i>`;
      item.append(healthLabel(name));
      box.appendChild(item);
    }
  }
}

function sampleValue(band, name, a, b) {
  const vb = b.values[name];
  if (!band.rate) return Number.isFinite(vb) ? vb * band.scale : NaN;
  const va = a.values[name];
  if (!Number.isFinite(va) || !Number.isFinite(vb) || b.rateT <= a.rateT) return NaN;
  return Math.max(0, (vb - va) / (b.rateT - a.rateT));
}

export function drawPlot(names) {
  const cv = $("health-plot"), g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  const now = performance.now() / 1000;
  const x = (t) => cv.width * (1 - (now - t) / PLOT_SECONDS); // scrolls even when no data comes
  const list = bands(names);
  const bandH = cv.height / list.length;
  g.font = "10px system-ui, sans-serif";
  list.forEach((band, bi) => {
    const top = bi * bandH;
    const points = band.series.map(([name]) => history.slice(1).map((b, i) =>
      [b.t, sampleValue(band, name, history[i], b)]));
    const peak = Math.max(band.floor, ...points.flat().map(([, v]) => (Number.isFinite(v) ? v : 0)));
    g.fillStyle = "#222"; g.fillRect(0, top + bandH - 1, cv.width, 1);
    band.series.forEach(([, colour], si) => {
      g.strokeStyle = colour;
      g.beginPath();
      let pen = false;
      for (const [t, v] of points[si]) {
        if (!Number.isFinite(v)) { pen = false; continue; }
        const y = top + 4 + (bandH - 6) * (1 - v / peak);
        pen ? g.lineTo(x(t), y) : g.moveTo(x(t), y);
        pen = true;
      }
      g.stroke();
    });
    g.fillStyle = "#889";
    g.fillText(`${peak < 10 ? peak.toPrecision(2) : peak.toFixed(0)} ${band.unit}`, 3, top + 11);
  });
}
