"""The decoder's live view: a minimal page, the speaker list as JSON, and the meeting as MJPEG.

``GET /`` the page (speaker list refreshed every second, the meeting stream below it),
``GET /speakers.json`` ``{"speakers": [{"name", "frames", "latency_ms"}...], "frame": n}``,
``GET /stream.mjpg`` ``multipart/x-mixed-replace`` JPEG frames as the meeting is rendered,
``GET /snapshot.jpg`` the latest frame. Standard library HTTP server on its own threads, loopback
by default; at most ``max_streams`` concurrent streams, each ending when the view closes.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["LiveView"]

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>facecodec meeting</title>
<style>body{font-family:sans-serif;background:#1d2026;color:#e8e8e8;margin:1em}
li{margin:.2em 0}img{max-width:100%;border:1px solid #444}</style></head>
<body><h1>facecodec meeting <span id="room"></span></h1>
<ul id="speakers"><li>waiting for speakers...</li></ul>
<img id="view" alt="meeting">
<script>
async function refresh() {
  try {
    const r = await fetch('/speakers.json', {cache: 'no-store'});
    const s = await r.json();
    document.getElementById('room').textContent = s.room;
    const ul = document.getElementById('speakers');
    ul.innerHTML = '';
    for (const p of s.speakers) {
      const li = document.createElement('li');
      li.className = 'speaker';
      li.textContent = p.name + ': ' + p.frames + ' frames, ' + p.latency_ms + ' ms';
      ul.appendChild(li);
    }
    document.body.dataset.frame = s.frame;
  } catch (e) {}
}
setInterval(refresh, 500); refresh();
// The stream never ends: start it after the page's load event.
window.addEventListener('load', () => { document.getElementById('view').src = '/stream.mjpg'; });
</script></body></html>
"""


class LiveView:
    """Serve the latest meeting image and speaker list on ``host:port`` (``port=0``: any free)."""

    def __init__(
        self, *, host: str = "127.0.0.1", port: int = 0, room: str = "", max_streams: int = 8
    ) -> None:
        self._cond = threading.Condition()
        self._jpeg = b""
        self._frame = 0
        self._speakers: list[dict[str, Any]] = []
        self._room = room
        self._closed = False
        self._streams = threading.BoundedSemaphore(max_streams)
        view = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:  # quiet
                return

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(200, "text/html; charset=utf-8", PAGE.encode())
                elif path == "/speakers.json":
                    with view._cond:
                        body = {"room": view._room, "speakers": view._speakers, "frame": view._frame}
                    self._send(200, "application/json", json.dumps(body).encode())
                elif path == "/snapshot.jpg":
                    with view._cond:
                        jpeg = view._jpeg
                    if jpeg:
                        self._send(200, "image/jpeg", jpeg)
                    else:
                        self._send(503, "text/plain", b"no frame yet")
                elif path == "/stream.mjpg":
                    self._stream()
                else:
                    self._send(404, "text/plain", b"not found")

            def _send(self, code: int, ctype: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _stream(self) -> None:
                if not view._streams.acquire(blocking=False):
                    self._send(503, "text/plain", b"too many viewers")
                    return
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                    self.send_header("Cache-Control", "no-store")
                    self.end_headers()
                    seen = -1
                    while True:
                        with view._cond:
                            view._cond.wait_for(
                                lambda seen=seen: view._closed or view._frame != seen, timeout=5.0
                            )
                            if view._closed:
                                return
                            jpeg, seen = view._jpeg, view._frame
                        if not jpeg:
                            continue
                        self.wfile.write(
                            b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                            + str(len(jpeg)).encode()
                            + b"\r\n\r\n"
                            + jpeg
                            + b"\r\n"
                        )
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    return
                finally:
                    view._streams.release()

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.port = int(self._server.server_address[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="liveview", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def update(
        self, image_rgb: NDArray[np.uint8], speakers: list[dict[str, Any]], *, quality: int = 80
    ) -> None:
        """Publish a new meeting image (RGB) and speaker list."""
        ok, jpeg = cv2.imencode(
            ".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
        )
        with self._cond:
            if ok:
                self._jpeg = jpeg.tobytes()
            self._speakers = speakers
            self._frame += 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
