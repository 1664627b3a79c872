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
