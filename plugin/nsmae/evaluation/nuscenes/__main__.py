"""``python -m nsmae.evaluation.nuscenes``: the command line of :mod:`nsmae.evaluation.nuscenes`."""

import sys

from nsmae.evaluation.nuscenes import main

sys.exit(main())
