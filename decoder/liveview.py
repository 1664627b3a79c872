"""The decoder's live view: a minimal page, the speaker list as JSON, and the meeting as MJPEG.

``GET /`` the page (speaker list refreshed every second, the meeting stream below it),
``GET /speakers.json`` ``{"speakers": [{"name", "frames", "latency_ms"}...], "frame": n}``,
``GET /stream.mjpg`` ``multipart/x-mixed-replace`` JPEG frames as the meeting is rendered,
``GET /snapshot.jpg`` the latest frame. One asyncio loop on one thread serves every connection
(no thread per viewer), loopback by default: at most ``max_connections`` open connections and
``max_streams`` streams (beyond: 503), a request's head within 8 KiB and 10 s, a viewer that does
not take a frame within 10 s dropped; streams end when the view closes.
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["LiveView"]

#: A request's head (request line and headers) must fit in this and arrive within REQUEST_S.
MAX_REQUEST_HEAD = 8192
REQUEST_S = 10.0
#: A viewer whose socket takes no frame for this long is disconnected.
SEND_S = 10.0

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
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        room: str = "",
        max_streams: int = 8,
        max_connections: int = 64,
    ) -> None:
        self._lock = threading.Lock()
        self._jpeg = b""
        self._frame = 0
        self._speakers: list[dict[str, Any]] = []
        self._room = room
        self._closed = False
        self._max_streams, self._max_connections = max_streams, max_connections
        self.streams = self.connections = 0
        self._loop = asyncio.new_event_loop()
        self._frame_event: asyncio.Event | None = None
        self._server: asyncio.Server | None = None
        self.port = 0
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(
            target=self._run, args=(host, port, ready, failure), name="liveview", daemon=True
        )
        self._thread.start()
        ready.wait(10)
        if failure:
            raise failure[0]

    # -- the loop's thread ----------------------------------------------------------------------
    def _run(self, host: str, port: int, ready: threading.Event, failure: list[BaseException]) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._frame_event = asyncio.Event()
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._serve, host, port, limit=MAX_REQUEST_HEAD)
            )
            self.port = int(self._server.sockets[0].getsockname()[1])
        except OSError as exc:
            failure.append(exc)
            ready.set()
            self._loop.close()
            return
        ready.set()
        try:
            self._loop.run_forever()
        finally:
            tasks = [t for t in asyncio.all_tasks(self._loop) if not t.done()]
            for task in tasks:
                task.cancel()
            self._loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
            self._loop.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.connections >= self._max_connections:
            writer.close()
            return
        self.connections += 1
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_S)
            method, _, rest = head.split(b"\r\n", 1)[0].decode("latin-1").partition(" ")
            path = rest.split(" ", 1)[0].split("?", 1)[0]
            if method != "GET":
                await self._send(writer, 405, "text/plain", b"only GET")
            elif path == "/":
                await self._send(writer, 200, "text/html; charset=utf-8", PAGE.encode())
            elif path == "/speakers.json":
                with self._lock:
                    body = {"room": self._room, "speakers": self._speakers, "frame": self._frame}
                await self._send(writer, 200, "application/json", json.dumps(body).encode())
            elif path == "/snapshot.jpg":
                with self._lock:
                    jpeg = self._jpeg
                if jpeg:
                    await self._send(writer, 200, "image/jpeg", jpeg)
                else:
                    await self._send(writer, 503, "text/plain", b"no frame yet")
            elif path == "/stream.mjpg":
                await self._stream(reader, writer)
            else:
                await self._send(writer, 404, "text/plain", b"not found")
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError, TimeoutError, OSError):
            pass  # a broken, oversized, slow or vanished client: its connection is closed
        finally:
            self.connections -= 1
            writer.close()

    async def _send(self, writer: asyncio.StreamWriter, code: int, ctype: str, body: bytes) -> None:
        reason = {200: "OK", 404: "Not Found", 405: "Method Not Allowed", 503: "Service Unavailable"}[code]
        writer.write(
            f"HTTP/1.1 {code} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
            "Cache-Control: no-store\r\nConnection: close\r\n\r\n".encode()
            + body
        )
        await asyncio.wait_for(writer.drain(), SEND_S)

    async def _stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.streams >= self._max_streams:
            await self._send(writer, 503, "text/plain", b"too many viewers")
            return
        self.streams += 1
        # The viewer sends nothing more: a read that ends means it went away.
        gone = asyncio.ensure_future(reader.read(1))
        try:
            writer.write(
                b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=frame\r\n"
                b"Cache-Control: no-store\r\nConnection: close\r\n\r\n"
            )
            await asyncio.wait_for(writer.drain(), SEND_S)
            seen = -1
            while not self._closed and not gone.done():
                with self._lock:
                    jpeg, frame = self._jpeg, self._frame
                if frame == seen or not jpeg:
                    event = self._frame_event
                    assert event is not None
                    waiting = asyncio.ensure_future(event.wait())
                    await asyncio.wait({waiting, gone}, timeout=5.0, return_when=asyncio.FIRST_COMPLETED)
                    waiting.cancel()
                    continue
                seen = frame
                writer.write(
                    b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                    + str(len(jpeg)).encode()
                    + b"\r\n\r\n"
                    + jpeg
                    + b"\r\n"
                )
                await asyncio.wait_for(writer.drain(), SEND_S)
        finally:
            gone.cancel()
            self.streams -= 1

    def _notify(self) -> None:
        # Every stream waiting on the current event wakes; the next wait uses a new one.
        event, self._frame_event = self._frame_event, asyncio.Event()
        if event is not None:
            event.set()

    def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        self._notify()
        self._loop.call_later(0.2, self._loop.stop)

    # -- the caller's thread ----------------------------------------------------------------------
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
        with self._lock:
            if ok:
                self._jpeg = jpeg.tobytes()
            self._speakers = speakers
            self._frame += 1
        if not self._closed:
            self._loop.call_soon_threadsafe(self._notify)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._shutdown)
        self._thread.join(timeout=5)
