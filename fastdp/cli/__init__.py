"""The `fastdp` command line: a thin Typer layer, one module per command (parse the flags, call the
library, print with rich). May import every other fastdp package; nothing imports it.
"""
