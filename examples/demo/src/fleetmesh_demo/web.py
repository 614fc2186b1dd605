"""The demo's web view: the live table, telemetry, commands and the merged map in a browser.

A small HTTP server on 127.0.0.1 (the gateway's :mod:`fleetmesh.gateway.http`):

* ``GET /``: one self-contained page that polls ``/api/view`` every second;
* ``GET /api/view``: the same data as the terminal view, as JSON;
* ``GET /map.png``: the latest merged map (404 until there is one).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from fleetmesh.gateway.http import HttpLimits, HttpServer, Request, Response
from fleetmesh.gateway.watch import RobotTable

__all__ = ["WebView"]

_LIMITS = HttpLimits(max_connections=64, idle_timeout=30.0)
"""A browser or two: few connections, idle ones kept 30 s."""


class WebView:
    """Serves what the demo's :class:`~fleetmesh_demo.stack.Status` and robot table hold."""

    def __init__(self, table: RobotTable, status: Any, progress: Callable[[], float]):
        self.table = table
        self.status = status
        self.progress = progress
        self.url = ""
        self._server: HttpServer | None = None
        self._png: tuple[int, bytes] | None = None

    async def start(self, port: int) -> str:
        """Listen on 127.0.0.1:``port`` (0: any free port); returns the page's URL."""
        self._server = HttpServer(self.handle, host="127.0.0.1", port=port, limits=_LIMITS, max_body=0,
                                  name="demo web")
        bound = await self._server.start()
        self.url = f"http://127.0.0.1:{bound}/"
        return self.url

    async def close(self) -> None:
        if self._server is not None:
            await self._server.close()
            self._server = None

    async def handle(self, req: Request) -> Response:
        """One request: the page, the view as JSON, or the map image."""
        if req.method != "GET":
            return Response.error(405, "only GET")
        if req.path == "/":
            return Response(200, PAGE.encode(), "text/html; charset=utf-8")
        if req.path == "/api/view":
            return Response.json(200, self.view())
        if req.path == "/map.png":
            png = await self.map_png()
            return Response(200, png, "image/png") if png is not None else Response.error(404, "no merged map yet")
        return Response.error(404, f"no such page: {req.path}")

    def view(self) -> dict[str, Any]:
        """Everything the page shows."""
        status = self.status
        rows = [dict(zip(RobotTable.HEADER, (c.strip() for c in row), strict=True)) for row in self.table.rows()]
        merged = None
        if status.merged is not None:
            rep = status.report
            merged = {"width": status.merged.width, "height": status.merged.height,
                      "resolution": status.merged.resolution, "merges": status.merges,
                      "inputs": rep.get("inputs", 0), "left_out": rep.get("left_out", [])}
        return {"header": list(RobotTable.HEADER), "robots": rows, "counters": self.table.render_stats(),
                "telemetry": dict(sorted(status.telemetry.items())), "commands": list(status.events),
                "merged": merged, "exploration": round(self.progress(), 3)}

    async def map_png(self) -> bytes | None:
        """The merged map as PNG, encoded once per merge."""
        status = self.status
        if status.merged is None:
            return None
        if self._png is None or self._png[0] != status.merges:
            self._png = (status.merges, await asyncio.to_thread(_encode, status.merged))
        return self._png[1]


def _encode(grid: Any) -> bytes:
    import cv2

    from fleetmesh.mapmerge.grid import from_occupancy_grid, map_image

    ok, buf = cv2.imencode(".png", map_image(from_occupancy_grid(grid)))
    if not ok:
        raise RuntimeError("OpenCV could not encode the merged map")
    return bytes(buf)


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>fleetmesh demo</title>
<style>
 body { font: 14px system-ui, sans-serif; margin: 1.5em; color: #222; }
 h1 { font-size: 1.3em; } h2 { font-size: 1.05em; margin-top: 1.4em; }
 table { border-collapse: collapse; } td, th { padding: .2em .7em; text-align: left; border-bottom: 1px solid #ddd; }
 th { background: #f3f3f3; } td.online { color: #087f23; } td.offline { color: #b00020; }
 #layout { display: flex; gap: 2em; flex-wrap: wrap; } #map img { max-width: 640px; image-rendering: pixelated;
 border: 1px solid #ccc; } pre { background: #f7f7f7; padding: .6em; }
</style></head>
<body>
<h1>fleetmesh demo: robots on the bus</h1>
<div id="layout">
 <div><table id="robots"></table><p id="summary"></p>
  <h2>Telemetry</h2><pre id="telemetry"></pre>
  <h2>Commands</h2><pre id="commands"></pre>
  <h2>Gateway counters</h2><pre id="counters"></pre></div>
 <div id="map"><h2>Merged map</h2><p id="mapinfo">waiting for the robots' maps</p><img id="mapimg" alt=""></div>
</div>
<script>
const text = (id, lines) => { document.getElementById(id).textContent = lines.join("\\n") || "-"; };
let merges = -1;
async function refresh() {
  let v;
  try { v = await (await fetch("/api/view")).json(); } catch (e) { return; }
  const t = document.getElementById("robots");
  t.replaceChildren();
  const head = t.insertRow();
  for (const h of v.header) { const th = document.createElement("th"); th.textContent = h; head.appendChild(th); }
  for (const r of v.robots) {
    const row = t.insertRow();
    for (const h of v.header) {
      const c = row.insertCell(); c.textContent = r[h];
      if (h === "PRESENCE") c.className = r[h];
    }
  }
  const online = v.robots.filter(r => r.PRESENCE === "online").length;
  document.getElementById("summary").textContent = `${v.robots.length} robots, ${online} online`;
  text("telemetry", Object.entries(v.telemetry).map(([k, x]) => `${k}: ${x}`));
  text("commands", v.commands);
  text("counters", v.counters);
  const info = document.getElementById("mapinfo");
  if (v.merged) {
    const m = v.merged;
    info.textContent = `${m.width}x${m.height} cells at ${m.resolution.toFixed(2)} m, ` +
      `${m.inputs - m.left_out.length} robot maps merged, ${m.merges} merges, exploration ` +
      `${Math.round(v.exploration * 100)}%`;
    if (m.merges !== merges) { merges = m.merges; document.getElementById("mapimg").src = "/map.png?n=" + merges; }
  } else {
    info.textContent = `waiting for the robots' maps (exploration ${Math.round(v.exploration * 100)}%)`;
  }
}
refresh(); setInterval(refresh, 1000);
</script>
</body></html>
"""
