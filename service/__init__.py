"""Brass's HTTP API, its settings and the ``brass`` command line."""

__version__ = "0.1.0"
