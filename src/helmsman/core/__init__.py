"""The primitives: distributions, networks, buffers, returns, normalizers, filters, optimizer steps.

Stateless functions or self-contained modules that know nothing of runs, envs or algorithms; every
other layer builds on them, and they import no other layer.
"""
