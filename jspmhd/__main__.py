"""``python -m jspmhd``: the command line, as the ``jspmhd`` command
(`jspmhd.cli.console_main`)."""

import sys

from .cli import console_main

sys.exit(console_main())
