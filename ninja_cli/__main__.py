"""`python -m ninja_cli` behaves like the `roboninja` console script."""

from ninja_cli.cli import main

main()
