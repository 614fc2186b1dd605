// fleetmesh dashboard: polls /api/view, draws the site map and the robots on a canvas, sends site move_to.
// No library: plain DOM and canvas. window.fleetmesh exposes what is drawn (the browser tests read it).
"use strict";
(() => {
  const COLORS = {
    idle: "#2e7d32", moving: "#1565c0", charging: "#00838f", docking: "#00838f", paused: "#f9a825",
    waiting: "#f9a825", manual: "#6a1b9a", error: "#c62828", emergency_stop: "#b71c1c", offline: "#757575",
    unknown: "#424242",
  };
  const POLL_MS = 500;
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const api = { view: null, map: null, fit: null, drawn: [], selected: null, polls: 0, error: null };
  window.fleetmesh = api;

  const keyOf = (r) => `${r.fleet}/${r.robot_id}`;
  const colorOf = (r) => (r.online ? COLORS[r.state] || COLORS.unknown : COLORS.offline);
  const text = (id, lines) => { $(id).textContent = lines.length ? lines.join("\n") : "-"; };
  const el = (tag, props = {}, children = []) => {
    const e = Object.assign(document.createElement(tag), props);
    for (const c of children) e.append(c);
    return e;
  };

  // ------------------------------------------------------------------ geometry: site metres <-> canvas pixels
  function bounds(view) {
    if (api.map) {
      const m = api.map;
      return { x: m.origin.x, y: m.origin.y, w: m.width * m.resolution, h: m.height * m.resolution };
    }
    const pts = view.robots.map((r) => r.site_pose);
    if (!pts.length) return { x: -5, y: -5, w: 10, h: 10 };
    const xs = pts.map((p) => p.x), ys = pts.map((p) => p.y);
    const x0 = Math.min(...xs) - 2, y0 = Math.min(...ys) - 2;
    return { x: x0, y: y0, w: Math.max(10, Math.max(...xs) + 2 - x0), h: Math.max(10, Math.max(...ys) + 2 - y0) };
  }
  // uniform scale, centred: the whole map (or the robots) fits the canvas
  function fitTo(b) {
    const W = canvas.clientWidth, H = canvas.clientHeight;
    const scale = Math.min(W / b.w, H / b.h);
    return { ...b, scale, ox: (W - b.w * scale) / 2, oy: (H - b.h * scale) / 2, W, H };
  }
  api.toCanvas = (x, y, f = api.fit) => [f.ox + (x - f.x) * f.scale, f.oy + (f.h - (y - f.y)) * f.scale];
  api.fromCanvas = (px, py, f = api.fit) => [f.x + (px - f.ox) / f.scale, f.y + f.h - (py - f.oy) / f.scale];

  // ------------------------------------------------------------------ the site map image
  async function loadMap(version) {
    const m = await (await fetch("/api/map")).json();
    if (!m.cells) { api.map = null; return; }
    const raw = atob(m.cells);
    const img = new ImageData(m.width, m.height);
    for (let row = 0; row < m.height; row++) {
      const out = (m.height - 1 - row) * m.width; // grid row 0 is the lowest y: the image's bottom row
      for (let col = 0; col < m.width; col++) {
        let v = raw.charCodeAt(row * m.width + col); if (v > 127) v -= 256;
        const g = v < 0 ? 205 : Math.round(254 - (v / 100) * 254);
        const i = (out + col) * 4;
        img.data[i] = img.data[i + 1] = img.data[i + 2] = g; img.data[i + 3] = 255;
      }
    }
    const off = document.createElement("canvas");
    off.width = m.width; off.height = m.height;
    off.getContext("2d").putImageData(img, 0, 0);
    api.map = { ...m, cells: undefined, image: off, version: m.version ?? version };
  }

  // ------------------------------------------------------------------ drawing
  function draw() {
    const view = api.view;
    if (!view) return;
    const dpr = window.devicePixelRatio || 1;
    if (canvas.width !== canvas.clientWidth * dpr) { canvas.width = canvas.clientWidth * dpr; canvas.height = canvas.clientHeight * dpr; }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#cdcdcd"; ctx.fillRect(0, 0, canvas.clientWidth, canvas.clientHeight);
    const f = (api.fit = fitTo(bounds(view)));
    if (api.map) {
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(api.map.image, f.ox, f.oy, f.w * f.scale, f.h * f.scale);
    }
    const radius = Math.max(7, 0.3 * f.scale);
    api.drawn = [];
    for (const r of view.robots) {
      const color = colorOf(r);
      if (r.trail.length > 1) {
        ctx.beginPath();
        r.trail.forEach(([x, y], i) => { const [px, py] = api.toCanvas(x, y); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
        ctx.strokeStyle = color; ctx.globalAlpha = 0.45; ctx.lineWidth = 2; ctx.stroke(); ctx.globalAlpha = 1;
      }
    }
    for (const r of view.robots) {
      const p = r.site_pose, [px, py] = api.toCanvas(p.x, p.y), color = colorOf(r), key = keyOf(r);
      if (key === api.selected) {
        ctx.beginPath(); ctx.arc(px, py, radius + 4, 0, 2 * Math.PI);
        ctx.strokeStyle = "#ff6f00"; ctx.lineWidth = 3; ctx.stroke();
      }
      ctx.beginPath(); ctx.arc(px, py, radius, 0, 2 * Math.PI);
      ctx.fillStyle = color; ctx.fill();
      ctx.lineWidth = 1.5; ctx.strokeStyle = "#fff";
      ctx.setLineDash(r.online ? [] : [3, 3]); ctx.stroke(); ctx.setLineDash([]);
      // the heading: a white nose from the rim inwards (the centre keeps the state colour)
      const c = Math.cos(p.theta), s = -Math.sin(p.theta); // canvas y grows downwards
      ctx.beginPath(); ctx.moveTo(px + c * radius * 0.4, py + s * radius * 0.4); ctx.lineTo(px + c * radius, py + s * radius);
      ctx.strokeStyle = "#fff"; ctx.lineWidth = 2.5; ctx.stroke();
      ctx.fillStyle = "#111"; ctx.font = "11px system-ui, sans-serif";
      ctx.fillText(r.robot_id, px + radius + 3, py - radius + 2);
      api.drawn.push({ key, fleet: r.fleet, robot_id: r.robot_id, x: px, y: py, theta: p.theta, color, radius });
    }
  }

  // ------------------------------------------------------------------ panels
  function renderTable(view) {
    const t = $("robots");
    const head = [...view.header, "SITE X", "SITE Y", "SITE θ"];
    const rows = [...view.robots, ...view.unregistered].sort((a, b) => keyOf(a).localeCompare(keyOf(b)));
    t.replaceChildren(el("tr", {}, head.map((h) => el("th", { textContent: h }))));
    for (const r of rows) {
      const p = r.site_pose;
      const tr = el("tr");
      tr.dataset.key = keyOf(r);
      if (keyOf(r) === api.selected) tr.className = "selected";
      view.header.forEach((h, i) => {
        const td = el("td", { textContent: r.row[h] });
        if (h === "PRESENCE") td.className = r.row[h];
        if (i === 1) td.prepend(el("span", { className: "swatch", style: `background:${colorOf(r)}` }));
        tr.append(td);
      });
      for (const v of p ? [p.x.toFixed(2), p.y.toFixed(2), (p.theta * 180 / Math.PI).toFixed(1)] : ["-", "-", "-"])
        tr.append(el("td", { textContent: v }));
      tr.addEventListener("click", () => select(keyOf(r)));
      t.append(tr);
    }
    const online = rows.filter((r) => r.online).length;
    $("summary").textContent = `${rows.length} robots, ${online} online, ${view.robots.length} on the site map`;
  }

  function renderReplies(view) {
    $("replies").replaceChildren(...view.replies.map((c) => {
      const t = c.target;
      const li = el("li", { className: "reply" });
      li.dataset.id = c.id;
      li.append(`${new Date(c.sent * 1000).toLocaleTimeString()} move_to (${t.x.toFixed(2)}, ${t.y.toFixed(2)}, ` +
        `${(t.theta * 180 / Math.PI).toFixed(0)}°) in ${t.frame_id} → ${c.fleet}/${c.robot_id}: `,
        el("b", { className: `st-${c.status}`, textContent: c.status }), c.message ? ` ${c.message}` : "");
      return li;
    }));
  }

  function renderCommandBar(view) {
    const bar = $("commandbar");
    if (!view.commands) { bar.replaceChildren(); bar.hidden = true; return; } // a read-only page: no controls
    bar.hidden = false;
    const r = [...view.robots, ...view.unregistered].find((x) => keyOf(x) === api.selected);
    let msg;
    if (!r) msg = "Click a robot, then click the map to send it there (site move_to).";
    else if (!r.commandable) msg = `${api.selected}: platform ${view.platform} may not command it.`;
    else if (!r.site_pose) msg = `${api.selected} is not on the site map (${r.reason}): no site command.`;
    else msg = `${api.selected} selected: click the map to send it there (as ${view.platform || "this dashboard"}).`;
    const cancel = el("button", { id: "deselect", textContent: "deselect" });
    cancel.addEventListener("click", () => select(null));
    bar.replaceChildren(el("span", { id: "hint", textContent: msg }), ...(r ? [cancel] : []));
  }

  function render() {
    const view = api.view;
    $("title").textContent = view.title;
    document.title = view.title;
    $("who").textContent = `site ${view.site} · ${view.commands ? "commands as " + (view.platform || "-") : "read-only"}` +
      (view.platform && !view.commands ? ` (platform ${view.platform})` : "");
    const m = view.map;
    $("mapinfo").textContent = m
      ? `${m.source}: ${m.width}x${m.height} cells at ${m.resolution.toFixed(3)} m, origin (${m.origin.x.toFixed(2)}, ${m.origin.y.toFixed(2)})`
      : "no site map yet (robots drawn on a blank site)";
    renderTable(view);
    $("unregistered").replaceChildren(...view.unregistered.map((r) =>
      el("li", { textContent: `${keyOf(r)}: ${r.reason}` })));
    text("telemetry", view.telemetry);
    text("counters", view.counters);
    renderReplies(view);
    renderCommandBar(view);
    $("notes").replaceChildren(...Object.entries(view.notes).flatMap(([title, lines]) =>
      [el("h2", { textContent: title }), el("pre", { textContent: lines.join("\n") || "-" })]));
    draw();
  }

  function select(key) {
    api.selected = key;
    if (api.view) render();
  }
  api.select = select;

  // ------------------------------------------------------------------ commands
  async function sendTo(robot, x, y) {
    const p = robot.site_pose;
    const theta = Math.atan2(y - p.y, x - p.x);
    const res = await fetch("/api/command", {
      method: "POST", headers: { "content-type": "application/json" },
      body: JSON.stringify({ fleet: robot.fleet, robot_id: robot.robot_id, x, y, theta }),
    });
    const body = await res.json();
    api.lastPost = { status: res.status, body };
    if (!res.ok) $("hint").textContent = `refused (${res.status}): ${body.error}`;
    await poll();
  }

  canvas.addEventListener("click", (ev) => {
    if (!api.view || !api.fit) return;
    const rect = canvas.getBoundingClientRect();
    const px = ev.clientX - rect.left, py = ev.clientY - rect.top;
    const hit = api.drawn.find((d) => Math.hypot(d.x - px, d.y - py) <= d.radius + 4);
    if (hit) { select(hit.key); return; }
    const robot = api.view.robots.find((r) => keyOf(r) === api.selected);
    if (api.view.commands && robot && robot.commandable) {
      const [x, y] = api.fromCanvas(px, py);
      sendTo(robot, x, y);
    }
  });

  // ------------------------------------------------------------------ polling
  async function poll() {
    try {
      const view = await (await fetch("/api/view")).json();
      if (view.map && (!api.map || api.map.version !== view.map.version)) await loadMap(view.map.version);
      if (!view.map) api.map = null;
      api.view = view; api.polls++; api.error = null;
      $("status").textContent = ""; $("status").className = "";
      render();
    } catch (e) {
      api.error = String(e);
      $("status").textContent = "dashboard unreachable"; $("status").className = "stale";
    }
  }
  poll();
  setInterval(poll, POLL_MS);
  window.addEventListener("resize", draw);
})();
