"""Policies, evaluation and the ``tacgraph`` command line."""
