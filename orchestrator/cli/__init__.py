"""The ``rpic`` command line: one module per command group, shared options in ``options``."""
