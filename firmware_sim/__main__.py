"""``python -m firmware_sim``: run the node, with the same options as ``vimu run``."""
from firmware_sim.app import main

raise SystemExit(main())
