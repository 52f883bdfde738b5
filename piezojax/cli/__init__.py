"""The command line: one module per subcommand; the only place that touches argparse, the
file layout of outputs and float64 enabling."""

from piezojax.cli.app import console, main

__all__ = ["console", "main"]
