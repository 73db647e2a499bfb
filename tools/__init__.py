"""The ``vimu`` command line: one module per subcommand, thin (parse, call the library, print)."""
