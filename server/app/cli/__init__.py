"""The ``robotino-slam`` command line: one module per sub-command, parsed in ``main``."""
