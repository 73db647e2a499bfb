"""``python -m vimu``: the ``vimu`` command line (``python -m vimu run``, ``python -m vimu config list``, ...)."""
from vimu.tools.cli import main

raise SystemExit(main())
