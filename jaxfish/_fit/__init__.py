"""Fits to the fish data: one least-squares engine, its diagnostics, the open-loop, IMP and
time-domain fits, and the held-out model comparison."""
