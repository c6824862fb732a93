"""Laser scans to 3D points: beam geometry and projection, the chunked map store, the trajectory
log."""
