"""``python -m priorbake``: the command line."""

from priorbake.entry import main

main()
