"""The command line (the composition root: the only place that sees the package, its solvers and its bench)."""

from hcci_mpc.cli.main import main

__all__ = ["main"]
