"""``python -m helmsman``: the command-line tool, as the ``helmsman`` script runs it."""

from helmsman.tools.cli import main

raise SystemExit(main())
