"""``python -m nsmae.evaluation.kitti``: the command line of :mod:`nsmae.evaluation.kitti.cli`."""

import sys

from nsmae.evaluation.kitti.cli import main

sys.exit(main())
