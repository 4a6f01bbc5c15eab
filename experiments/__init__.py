"""Experiments run from the checkout: the depth-supervision study (`python -m experiments.study`, docs/study.md)."""
