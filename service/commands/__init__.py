"""One module per `derivscope` command: each adds its own sub-parser (``add_parser``) and
runs the command (``run(args) -> int``); heavy imports stay inside ``run``."""
