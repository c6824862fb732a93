"""The lockstep simulation, accuracy metrics and evaluation, synthetic event streams, and the
harness that tests and benchmarks share. Imports server.core and server.io."""
