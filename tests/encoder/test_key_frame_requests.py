"""Key-frame requests at the encoder (issue 15, item 3): granted at most every 0.25 s however many
arrive, and never lost while they wait."""

from encoder.process import KEY_FRAME_REQUEST_MIN_S, KeyFrameRequests


def test_a_flood_of_requests_gives_at_most_one_key_frame_per_interval():
    requests = KeyFrameRequests()
    granted = []
    for frame in range(250):  # 10 s at 25 fps, 40 requests between two frames
        now = frame * 0.04
        for _ in range(40):
            requests.ask()
        granted.append(requests.grant(now))
    assert requests.asked == 10_000
    # every 7th frame (0.28 s: 6 frames are 0.24 s), 36 key frames in 10 s, not 250
    assert sum(granted) == requests.granted == 36
    times = [f * 0.04 for f, g in enumerate(granted) if g]
    assert min(b - a for a, b in zip(times, times[1:], strict=False)) >= KEY_FRAME_REQUEST_MIN_S - 1e-9


def test_a_request_that_waits_is_granted_later_and_no_request_no_key_frame():
    requests = KeyFrameRequests()
    assert not requests.grant(0.0)  # nobody asked
    requests.ask()
    assert requests.grant(1.0)
    requests.ask()  # a late joiner right after: too soon ...
    assert not requests.grant(1.1)
    assert requests.grant(1.3)  # ... but kept, and granted once the interval is over
    assert not requests.grant(2.0)
