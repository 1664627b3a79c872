"""Starting facecodec's processes together: the one process harness (:mod:`launch.processes`,
used by ``make demo``, the benchmarks and the tests) and the demo orchestrator
(:mod:`launch.demo`, ``make demo``: a service, a router, encoders and a decoder on one machine).
Not part of the service: it starts the service as one of its processes."""
