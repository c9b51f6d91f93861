"""`python -m redundant_hil` is the `hil` command."""
import sys

from redundant_hil.tools.cli import main

sys.exit(main())
