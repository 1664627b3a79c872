"""What encoders, decoders, the service and the benchmarks share to talk to each other: below
``encoder/`` and ``decoder/``, above ``proto/`` (the pure formats).

- ``config``: the one zenoh config builder; ``session``: the session interface the loops use,
  over zenoh or an in-memory bus; ``router``: ``facecodec-router``; ``zenohd``: the pinned
  Rust router; ``access``: the routers' access control (pure).
- ``models``: fetching and caching speaker models; ``artifact_files``: model files on disk.
- ``room_keys``: a participant's end-to-end room keys from the service.
"""
