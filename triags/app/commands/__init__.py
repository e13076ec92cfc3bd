"""One module per ``triags`` command, each with ``add_arguments(parser)`` and ``run(args)``."""
