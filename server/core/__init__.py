"""The estimation and mapping core: events in, pose, map, landmarks and drive commands out.

No I/O and no clock: time comes from the events. Imports nothing above it (io, sim, app, web)."""
