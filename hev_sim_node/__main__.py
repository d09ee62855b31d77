"""``python -m hev_sim_node``: the simulator node (same as ``hev-sim-node``)."""
import sys

from .node import main

sys.exit(main())
