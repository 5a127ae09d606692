"""Training: the run session, the env collector, the two loops and the machinery they share.

The session (run folder, checkpoints, resume, evaluation), the collector of both loops, the
off-policy and on-policy loops, the one update definition and its eager and compiled steps, the
machine (threads, precision, compile), run files, metrics and trackers, and the options that cut
across algorithms (CAPS, exploration noise), each attached in one place. Imports ``core`` only.
"""
