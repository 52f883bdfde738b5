"""``python -m piezojax``: the same as the ``piezojax`` console script."""

from .cli import main

raise SystemExit(main())
