"""``python -m kecbf_ros.cli``: the same as the ``kecbf`` executable."""

import sys

from kecbf_ros.cli import main

sys.exit(main())
