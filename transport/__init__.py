"""What encoders, decoders, the service and the benchmarks share to talk to each other: below
``encoder/`` and ``decoder/``, above ``proto/`` (the pure wire formats)."""
