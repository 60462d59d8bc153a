"""`python3 -m cell ...`: the `cell` command without the console script (e.g. from a checkout)."""

from cell.app.cli import main

main()
