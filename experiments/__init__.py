"""Experiments that reproduce the papers' tables and figures (``python -m experiments.<name>``)."""
