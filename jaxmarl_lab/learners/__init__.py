"""Learners, one module per family: losses plus ``make_train``."""
