"""``python -m priorbake``: the command line."""

from priorbake.cli import main

main()
