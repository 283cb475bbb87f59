"""``python -m hiball_graph.dataset DIR [DIR...]``: validate dataset directories."""

import sys

from hiball_graph.dataset.maps import main

sys.exit(main())
