"""``python -m prefdist``: the ``prefdist`` command."""

from prefdist.cli import main

raise SystemExit(main())
