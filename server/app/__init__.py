"""The application: the session, event sources, recordings, auth, config, REST API and CLI.

``server.app.runner`` is the composition root: the only module that imports ``web``."""
