"""``python -m fleetdata``: the command line."""

from fleetdata.cli import main

raise SystemExit(main())
