"""helmsman's benchmark scripts, run from the repository root as ``python -m benchmarks.NAME``
(``--help`` lists each one's flags); their recorded figures are in ``benchmarks/RESULTS.md``."""
