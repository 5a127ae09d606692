"""The tools around runs: the ``helmsman`` command, sweeps, tuning, reports, export and enjoy."""
