"""``python -m magsphere``: the command line (see :mod:`magsphere.cli`)."""

from magsphere.cli import main

raise SystemExit(main())
