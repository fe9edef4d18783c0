"""Experiment runners behind the ``safevar`` commands: one module per command."""
