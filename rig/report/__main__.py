"""``python -m rig.report``: the report of a run folder, or ``--write-docs-layout``."""
import sys

from rig.report.compose import main

sys.exit(main())
