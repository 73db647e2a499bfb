"""``python -m vimu.firmware_sim``: run the node, with the same options as ``vimu run``."""
from vimu.firmware_sim.app import main

raise SystemExit(main())
