"""``python -m nsmae.evaluation.nuscenes``: the command line of :mod:`nsmae.evaluation.nuscenes.cli`."""

import sys

from nsmae.evaluation.nuscenes.cli import main

sys.exit(main())
