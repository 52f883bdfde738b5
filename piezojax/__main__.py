"""``python -m piezojax``: the same as the ``piezojax`` console script."""

from piezojax.cli.app import console

console()
