"""One module per `mvcap` sub-command. Each defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args)`.

Modules import their heavy dependencies inside `run`, so that `mvcap --help` stays fast.
"""

# Order is the order `mvcap --help` lists them.
COMMAND_MODULES = (
    "run",
    "node",
    "render",
    "detect",
    "simulate",
    "process",
    "export",
    "evaluate",
    "rigidbody",
    "markerset",
    "recover",
    "calibrate",
    "check_config",
    "list_devices",
    "bench",
)
