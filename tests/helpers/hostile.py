"""Hostile archives of issue 25, for the tests (declared sizes of at most 64 MB) and for
``bench/hostile.py`` (the outside test's 1 GiB and 400 MB replays): each is written in a stream,
never held whole in memory."""

from __future__ import annotations

import gzip
import io
import selectors
import socket
import struct
import tarfile
import threading
import time
import zipfile
from pathlib import Path

from transport.config import zenoh_config

__all__ = ["HalfOpen", "deep_names_zip", "header_bomb", "lying_zip", "timed_logins", "variant"]


def _tar_header(name: bytes, size: int, kind: bytes) -> bytes:
    info = tarfile.TarInfo("x")
    info.size = 0
    block = bytearray(info.tobuf(format=tarfile.USTAR_FORMAT))
    block[0:100] = name[:100].ljust(100, b"\0")
    block[124:136] = f"{size:011o}\0".encode()
    block[156:157] = kind
    block[148:156] = b" " * 8
    block[148:156] = f"{sum(block) & 0o777777:06o}\0 ".encode()
    return bytes(block)


def header_bomb(path: Path, kind: bytes, *, declared: int) -> Path:
    """A tar.gz whose first header, a GNU long name (``kind`` ``b"L"``) or a pax header
    (``b"x"``), declares ``declared`` bytes of data (a whole number of MiB), all sent: about
    1 MB on the wire per GiB declared."""
    with gzip.open(path, "wb", compresslevel=1) as out:
        out.write(_tar_header(b"././@LongLink", declared, kind))
        chunk = b"a" * (1 << 20)
        for _ in range(declared >> 20):
            out.write(chunk)
        out.write(b"\0" * 1024)
    return path


def lying_zip(path: Path, *, entries: int) -> Path:
    """A zip whose central directory holds ``entries`` entries (about 54 bytes each: 100 MB is
    about 1.9 M of them) while its end record says 1: a reader that trusts the end record
    passes an entry-count check and then reads the whole directory."""
    local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 0, 0, 0, 0, 1, 1, 8, 0) + b"f0000000" + b"x"
    with open(path, "wb") as out:
        out.write(local)
        start = out.tell()
        fixed = struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 0, 0, 0, 0, 1, 1, 8, 0, 0, 0, 0, 0, 0)
        batch = []
        for i in range(entries):
            batch.append(fixed + b"f%07d" % (i % 10_000_000))
            if len(batch) == 65536:
                out.write(b"".join(batch))
                batch.clear()
        out.write(b"".join(batch))
        size = out.tell() - start
        out.write(struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 1, 1, min(size, 0xFFFFFFFF), start, 0))
    return path


def deep_names_zip(path: Path, *, depth: int) -> Path:
    """A zip of one member ``depth`` folders deep (the outside test's 1,990 cost 12.4 s of CPU
    in a quadratic check before a 422 'maximum recursion depth exceeded')."""
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("a/" * depth + "f.txt", b"x")
    return path


class HalfOpen:
    """``n`` TCP connections to ``port`` from 127.0.0.2-9 that send nothing; a thread opens a new
    one whenever the server closes one (an attacker that keeps its connections). ``reopened``
    counts those."""

    def __init__(self, port: int, n: int) -> None:
        self.port, self.reopened = port, 0
        self.selector = selectors.DefaultSelector()
        for k in range(n):
            self._open(k)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._keep, daemon=True)
        self.thread.start()

    def _open(self, k: int) -> None:
        conn = socket.socket()
        conn.bind((f"127.0.0.{2 + k % 8}", 0))
        conn.setblocking(False)
        try:
            conn.connect(("127.0.0.1", self.port))
        except BlockingIOError:
            pass
        self.selector.register(conn, selectors.EVENT_READ, k)

    def _keep(self) -> None:
        while not self.stop.is_set():
            for key, _ in self.selector.select(timeout=0.2):
                conn = key.fileobj
                try:
                    closed = conn.recv(1) == b""
                except BlockingIOError:
                    closed = False
                except OSError:
                    closed = True
                if closed:
                    self.selector.unregister(conn)
                    conn.close()
                    self._open(key.data)
                    self.reopened += 1

    @property
    def held(self) -> int:
        return len(self.selector.get_map())

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        for key in list(self.selector.get_map().values()):
            key.fileobj.close()
        self.selector.close()


def timed_logins(
    port: int, *, user: str, password: str, tls_ca: Path | None = None, n: int = 20, spacing_s: float = 0.3
) -> list[float]:
    """Seconds each of ``n`` zenoh client logins at ``127.0.0.1:port`` took (``inf`` when
    refused or not done within 2 s), one every ``spacing_s``."""
    import zenoh

    extra: dict[str, object] = {
        "transport/auth/usrpwd/user": user,
        "transport/auth/usrpwd/password": password,
        "connect/timeout_ms": 2000,
    }
    if tls_ca is not None:
        extra["transport/link/tls/root_ca_certificate"] = str(tls_ca)
    endpoint = f"{'tls' if tls_ca else 'tcp'}/127.0.0.1:{port}"
    seconds = []
    for _ in range(n):
        t = time.perf_counter()
        try:
            session = zenoh.open(zenoh_config(mode="client", connect=[endpoint], extra=extra))
            seconds.append(time.perf_counter() - t)
            session.close()
        except zenoh.ZError:
            seconds.append(float("inf"))
        time.sleep(spacing_s)
    return seconds


def variant(archive: bytes, n: int) -> bytes:
    """The same corpus as other bytes (a zip comment), so that each upload is a blob of its own."""
    buffer = io.BytesIO(archive)
    with zipfile.ZipFile(buffer, "a") as z:
        z.comment = f"variant {n}".encode()
    return buffer.getvalue()
