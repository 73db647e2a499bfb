"""The frontends, on the top floor: the ``vimu`` command line and the pytest plugin.

One module per subcommand (``cli.SUBCOMMANDS`` lists them), thin: parse, call the library, print. A tool raises
a :class:`~vimu.firmware_sim.errors.VimuError` on bad input; ``cli`` (the entry point) prints it as one line and
exits 2, and ends a tool on SIGTERM as on Ctrl-C. What the subcommands share: ``common`` (the bus with its line,
``-o/--out``, the signals, the exit codes), ``argtypes`` (argparse with one-line errors, the value types),
``busargs`` (``-i/-c/-b``), ``nodeargs`` (the board's options of ``vimu run``, ``simulate``, ``pil``), ``status``
(``vimu run``'s status line), ``canutils`` (frames and log files). ``pytest_plugin``: the ``pytest11`` fixtures
(``vimu_node``, ``vimu_pil`` ...).
"""
