"""``python -m nsmae.evaluation.kitti``: the command line of :mod:`nsmae.evaluation.kitti`."""

import sys

from nsmae.evaluation.kitti import main

sys.exit(main())
