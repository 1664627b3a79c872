"""The room-key client sends the API key and receives the room keys: plain http:// only to the
loopback, or to an IP address in a network the operator names as trusted."""

import pytest

from transport.room_keys import RoomKeyClient


def client(url: str, network: str | None = None) -> RoomKeyClient:
    return RoomKeyClient(
        url, api_key="k", tenant="acme", room="standup", participant="dec-1", plain_http_network=network
    )


@pytest.mark.parametrize(
    "url",
    ["https://service.example:8000", "http://127.0.0.1:8000", "http://localhost:8000", "http://[::1]:8000"],
)
def test_https_and_loopback_http_are_accepted(url: str) -> None:
    assert client(url).url.endswith("/v1/rooms/standup/participants/dec-1")


@pytest.mark.parametrize("url", ["http://10.1.2.3:8000", "http://service.lan:8000", "http://0.0.0.0:8000"])
def test_plain_http_over_a_network_is_refused(url: str) -> None:
    with pytest.raises(
        ValueError, match="plain http:// would send the API key and the room keys unencrypted"
    ):
        client(url)


def test_a_named_network_allows_plain_http_to_its_addresses_only() -> None:
    assert client("http://10.1.2.3:8000", network="10.0.0.0/8")
    with pytest.raises(ValueError, match="unencrypted"):
        client("http://192.168.1.2:8000", network="10.0.0.0/8")
    with pytest.raises(ValueError, match="unencrypted"):
        client("http://service.lan:8000", network="10.0.0.0/8")  # an IP address in it, not a name
    with pytest.raises(ValueError, match="--insecure-http-network 'ten': not a network"):
        client("http://10.1.2.3:8000", network="ten")


@pytest.mark.slow
def test_asks_under_forged_future_kids_are_bounded_and_a_real_rotation_still_arrives(start_service) -> None:
    # The outside test's case: frames under the KIDs of future epochs made every decoder ask the
    # service for keys up to 5 times a second. Here 150 asks in 3 s bring nothing new.
    import time

    from tests.helpers.waiting import wait_for
    from transport.room_keys import FRUITLESS_ASK_BACKOFF_S, RoomKeyWatcher

    api, _, _ = start_service()
    url = api.url
    key = api.tenant("acme")["Authorization"].removeprefix("Bearer ")

    def member(name: str) -> RoomKeyClient:
        return RoomKeyClient(url, api_key=key, tenant="acme", room="standup", participant=name)

    decoder = member("dec-1")
    watcher = RoomKeyWatcher(decoder, refresh_s=30.0, first=decoder.join()).start()
    try:
        t = time.monotonic()
        while time.monotonic() - t < 3.0:
            watcher.refresh_now(5)  # a frame under a forged KID of epoch 5, 50 a second
            time.sleep(0.02)
        assert 1 <= watcher.requests <= 3.0 / FRUITLESS_ASK_BACKOFF_S + 1, watcher.requests
        # A genuine rotation (another member leaves) still reaches the decoder.
        other = member("dec-2")
        other.join()
        other.leave()
        wait_for(lambda: (watcher.refresh_now(1), watcher.latest.epoch)[1] == 1, timeout=5, interval=0.05)
    finally:
        watcher.close()
