"""Files: MCAP recording and reading, fast replay through the pipeline, map and trajectory exports.

Imports server.core only."""
