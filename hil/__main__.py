"""`python -m hil`: the `hil` console command, for a process that has no entry points installed."""

from hil.commands.main import main

raise SystemExit(main())
