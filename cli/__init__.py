"""The `mvcap` command line: the top layer, composing `web` and `appliance` (and `bench` from a checkout).

Owns argument parsing, dispatch to one module per sub-command (`cli.commands`) and the one-line error report.
NOT here: anything a command computes; that lives in the library packages below, which never import `cli`.
"""
