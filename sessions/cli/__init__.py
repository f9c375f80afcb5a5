"""The ``bbw`` command line: one module per command."""
