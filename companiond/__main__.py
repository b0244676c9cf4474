"""`python -m companiond` runs the command line."""

from companiond.cli import main

raise SystemExit(main())
