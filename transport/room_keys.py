"""A participant's side of room keys: join a room at the service, renew the lease, follow
rotations (``service/rooms.py`` is the other side; ``docs/deploy.md`` the design).

The keys come over the service's HTTP API with the tenant's API key (HTTPS in a deployment):
an authenticated channel that does not pass through the zenoh router, which must never see them.
Every request is bounded by ``timeout_s``; the watcher renews every ``refresh_s`` and at once when
asked, at most every :data:`MIN_REFRESH_GAP_S`. An ask for a newer epoch (a frame sealed under
one arrived) that brought no keys of that epoch (the frame's KID was forged) silences further
asks for newer epochs for :data:`FRUITLESS_ASK_BACKOFF_S`: frames under future KIDs made every
decoder ask the service 5 times a second. Asks for keys that do not open a frame (a restarted
service's) are bounded by the decoder (``decoder/meeting.py``) and not silenced; the lease
renewals go on meanwhile, so a genuine rotation under such an attack arrives within one
renewal.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import secrets
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

from proto.keys import check_name
from proto.sframe import RoomKeyBundle

__all__ = [
    "RoomKeyClient",
    "RoomKeyWatcher",
    "RoomKeysUnavailableError",
    "FRUITLESS_ASK_BACKOFF_S",
    "MIN_REFRESH_GAP_S",
    "add_room_key_arguments",
    "room_key_client",
    "read_api_key",
    "service_request",
]

log = logging.getLogger("facecodec.transport.room_keys")
MIN_REFRESH_GAP_S = 0.2
FRUITLESS_ASK_BACKOFF_S = 2.0


class RoomKeysUnavailableError(RuntimeError):
    """The service did not hand out the room's keys (named why). ``status``: the HTTP status it
    answered (``None``: it could not be reached, or its answer was not a bundle)."""

    def __init__(self, message: str, *, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status

    @property
    def refused(self) -> bool:
        """The service refused these credentials (401, 403): trying again will not help."""
        return self.status in (401, 403)


def check_plain_http(url: str, *, network: str | None = None) -> None:
    """Refuse an ``http://`` service URL (the API key and the room keys would cross the network
    unencrypted) unless its host is the loopback, or an IP address inside ``network`` (a CIDR the
    operator names as trusted: ``--insecure-http-network``).

    Raises
    ------
    ValueError
        What to use instead.
    """
    host = urllib.parse.urlsplit(url).hostname or ""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        address = None
    if host == "localhost" or (address is not None and address.is_loopback):
        return
    if network is not None:
        try:
            trusted = ipaddress.ip_network(network, strict=False)
        except ValueError:
            raise ValueError(
                f"--insecure-http-network {network!r}: not a network (e.g. 10.0.0.0/8)"
            ) from None
        if address is not None and address in trusted:
            return
    raise ValueError(
        f"service URL {url!r}: plain http:// would send the API key and the room keys unencrypted; "
        "use https://, or name the trusted network with --insecure-http-network CIDR (an IP address in it)"
    )


def service_request(url: str, method: str, body: bytes | None, *, api_key: str, timeout_s: float) -> bytes:
    """One request to the service's REST API with ``api_key`` (JSON ``body``), bounded by
    ``timeout_s``: the response's body (at most 1 MiB).

    Raises
    ------
    RoomKeysUnavailableError
        The service answered an error (its status and detail), or could not be reached.
    """
    request = urllib.request.Request(
        url,
        data=body,
        method=method,
        headers={"Authorization": f"Bearer {api_key}", "Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            return bytes(response.read(1 << 20))
    except urllib.error.HTTPError as exc:
        detail = exc.read(4096).decode("utf-8", "replace")
        raise RoomKeysUnavailableError(f"service answered {exc.code}: {detail}", status=exc.code) from None
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        raise RoomKeysUnavailableError(f"service at {url} unreachable: {exc}") from None


class RoomKeyClient:
    """One participant of one room at one service.

    Parameters
    ----------
    service_url
        The service's base URL, e.g. ``https://service.example:8000``.
    api_key
        The tenant's API key.
    participant
        This participant's name in the room (unique in it; :func:`proto.keys.check_name`).
    speaker
        The speaker this participant sends as (an encoder), or ``None`` (a decoder).
    """

    def __init__(
        self,
        service_url: str,
        *,
        api_key: str,
        tenant: str,
        room: str,
        participant: str,
        speaker: str | None = None,
        timeout_s: float = 2.0,
        plain_http_network: str | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        if not service_url.startswith(("http://", "https://")):
            raise ValueError(f"service URL {service_url!r}: expected http:// or https://")
        if service_url.startswith("http://"):
            check_plain_http(service_url, network=plain_http_network)
        self.url = (
            f"{service_url.rstrip('/')}/v1/rooms/{check_name(room, what='room')}/participants/"
            + check_name(participant, what="participant")
        )
        self.tenant = check_name(tenant, what="tenant")
        self.speaker = speaker
        #: A sender's Ed25519 public key, sent at every join (``proto/signing.py``).
        self.signing_key = signing_key
        self._api_key = api_key
        self.timeout_s = timeout_s

    def _request(self, method: str, body: bytes | None) -> bytes:
        return service_request(self.url, method, body, api_key=self._api_key, timeout_s=self.timeout_s)

    def join(self) -> RoomKeyBundle:
        """Join or renew: the room's current keys."""
        doc: dict[str, str] = {}
        if self.speaker:
            doc["speaker"] = self.speaker
            if self.signing_key is not None:
                doc["signing_key"] = self.signing_key.hex()
        body = json.dumps(doc).encode()
        data = self._request("POST", body)
        try:
            bundle = RoomKeyBundle.from_json(data)
        except ValueError as exc:
            raise RoomKeysUnavailableError(f"service's room keys: {exc}") from None
        if bundle.tenant != self.tenant:
            raise RoomKeysUnavailableError(
                f"service handed out keys of tenant {bundle.tenant}, not {self.tenant}"
            )
        if self.speaker is not None and (bundle.own is None or bundle.own.speaker != self.speaker):
            raise RoomKeysUnavailableError("service handed out no sending key for this speaker")
        if (
            self.signing_key is not None
            and bundle.own is not None
            and bundle.own.signing_key != self.signing_key
        ):
            raise RoomKeysUnavailableError(
                "service did not bind this sender's signing key (an older service?)"
            )
        return bundle

    def leave(self) -> None:
        """Leave the room (its keys rotate); quiet when the service is gone."""
        try:
            self._request("DELETE", None)
        except RoomKeysUnavailableError as exc:
            log.info("leaving the room: %s", exc)


class RoomKeyWatcher:
    """Renews a :class:`RoomKeyClient`'s lease on a thread of its own; every new bundle becomes
    :attr:`latest` and goes to ``on_bundle`` (from that thread). ``first``: the bundle the caller
    joined with (the first renewal then comes ``refresh_s`` later). :meth:`close` leaves the room."""

    def __init__(
        self,
        client: RoomKeyClient,
        *,
        on_bundle: Callable[[RoomKeyBundle], None] | None = None,
        refresh_s: float = 2.0,
        first: RoomKeyBundle | None = None,
    ) -> None:
        self.client = client
        self.refresh_s = refresh_s
        self._on_bundle = on_bundle
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.latest = first
        self._asked_epoch: int | None = None
        self._quiet_until = 0.0
        #: Renewals made so far (lease renewals and asks), for tests and metrics.
        self.requests = 0
        self._thread = threading.Thread(target=self._run, name="room-keys", daemon=True)

    def start(self) -> RoomKeyWatcher:
        self._thread.start()
        return self

    def refresh_now(self, epoch: int | None = None) -> None:
        """Renew as soon as possible: a frame sealed under ``epoch``, newer than the keys held,
        arrived (ignored for :data:`FRUITLESS_ASK_BACKOFF_S` after such an ask brought no keys
        of its epoch), or (``None``) a frame the keys held do not open."""
        if epoch is not None:
            if time.monotonic() < self._quiet_until:
                return
            self._asked_epoch = max(epoch, self._asked_epoch or 0)
        self._wake.set()

    def _run(self) -> None:
        last = 0.0 if self.latest is None else time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(timeout=max(0.0, self.refresh_s - (time.monotonic() - last)))
            if self._stop.is_set():
                return
            gap = time.monotonic() - last
            if gap < MIN_REFRESH_GAP_S:
                self._stop.wait(MIN_REFRESH_GAP_S - gap)
            self._wake.clear()
            asked_epoch, self._asked_epoch = self._asked_epoch, None
            last = time.monotonic()
            try:
                self.requests += 1
                bundle = self.client.join()
            except RoomKeysUnavailableError as exc:
                log.warning("room keys not renewed: %s", exc)
                continue
            if asked_epoch is not None and bundle.epoch < asked_epoch:
                # No keys of the epoch a frame claimed: its KID was forged (the asks that came
                # meanwhile are more of them).
                self._quiet_until = time.monotonic() + FRUITLESS_ASK_BACKOFF_S
                self._asked_epoch = None
                self._wake.clear()
            if self.latest is None or bundle != self.latest:
                self.latest = bundle
                if self._on_bundle is None:
                    continue
                try:
                    self._on_bundle(bundle)
                except Exception:  # the watcher never dies
                    log.exception("room key update failed")

    def close(self, *, leave: bool = True) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.client.timeout_s + 1.0)
        if leave:
            self.client.leave()


def add_room_key_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line options of end-to-end room keys (encoder and decoder alike)."""
    parser.add_argument(
        "--service-url",
        help="the enrolment service's URL: join the room there and seal (encoder) or open (decoder) "
        "every frame with the room's end-to-end keys (docs/deploy.md)",
    )
    parser.add_argument(
        "--insecure-http-network",
        metavar="CIDR",
        help="allow an http:// --service-url whose host is an IP address in this network (off by "
        "default: only https://, or http:// to the loopback)",
    )
    parser.add_argument(
        "--api-key-file",
        type=Path,
        help="the tenant's API key for --service-url (default: the FACECODEC_API_KEY variable)",
    )


def read_api_key(args: argparse.Namespace) -> str:
    """The API key the options name (``--api-key-file``, else ``FACECODEC_API_KEY``);
    ``ValueError`` when there is none."""
    if args.api_key_file is not None:
        try:
            api_key = str(args.api_key_file.read_text(encoding="utf-8")).strip()
        except OSError as exc:
            raise ValueError(f"--api-key-file {args.api_key_file}: {exc.strerror or exc}") from None
    else:
        api_key = os.environ.get("FACECODEC_API_KEY", "").strip()
    if not api_key:
        raise ValueError("--service-url needs the tenant's API key: --api-key-file or FACECODEC_API_KEY")
    return api_key


def room_key_client(
    args: argparse.Namespace,
    *,
    tenant: str,
    room: str,
    role: str,
    speaker: str | None,
    signing_key: bytes | None = None,
) -> RoomKeyClient | None:
    """The client the options ask for (``None`` without ``--service-url``); ``ValueError`` named.

    The participant's name is ``<role>-<speaker or random>-<random>``: unique in the room.
    """
    if not getattr(args, "service_url", None):
        return None
    api_key = read_api_key(args)
    participant = f"{role}-{(speaker or secrets.token_hex(4))[:40]}-{secrets.token_hex(3)}"
    return RoomKeyClient(
        args.service_url,
        api_key=api_key,
        tenant=tenant,
        room=room,
        participant=participant,
        speaker=speaker,
        plain_http_network=getattr(args, "insecure_http_network", None),
        signing_key=signing_key,
    )
