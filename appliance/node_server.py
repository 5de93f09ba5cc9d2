"""The capture nodes' fork server: one process, started at once by `mvcap run`, that loads what every node needs.

Owns `node_context()`, the multiprocessing context `ProcessCapture` starts its nodes with, and `prestart()`.
A node started with "spawn" re-imports everything (numpy, the node's modules, numba and its kernels, scipy for
the mock's stamps) in every child: about 2 s of CPU each, twice with two nodes, on the path from start to the
first fused frame set. With "forkserver" one server process pays it once, in parallel with the main process's
own imports (`prestart`, which `mvcap run` calls before it validates its config), and every node, a restarted
one too, is forked from it ready. The server is single-threaded (the kernels load only from the cache, never
compile, here), so nothing is forked mid-lock. Where the platform has no fork server, the nodes are spawned as before.

The server's preload (`multiprocessing.set_forkserver_preload`) is `_PRELOAD`: this module first, whose import
in the server loads the cached kernels, then the node's modules by name. NOT here: the nodes themselves
(`appliance.nodes`, which starts them in `node_context()`).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
from multiprocessing.context import ForkServerContext, SpawnContext

log = logging.getLogger(__name__)

_PARENT_ENV = "_MVCAP_NODE_SERVER_PARENT"
"""Set to the main process's pid while it starts the server: the preload then knows it runs in the server."""


_PRELOAD = (__name__, "appliance.nodes", "drivers.mock", "mvcap.detection")
"""What the server imports, in order: this module (its `_preload`), the node's modules, the default backend."""

_unavailable: str | None = None
"""Why the fork server could not start (no usable temporary directory for its socket): the nodes are spawned."""


def node_context() -> ForkServerContext | SpawnContext:
    """The context capture nodes start in: the fork server (preloading this module), else "spawn"."""
    if _unavailable is not None or "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(_PRELOAD))  # only read when the server starts
    return ctx


def prestart() -> None:
    """Start the fork server now (a no-op once it runs), so that it loads while this process goes on; where it
    cannot start (its socket needs a temporary directory), the nodes are spawned, as `node_context` then says."""
    global _unavailable  # noqa: PLW0603  (one fork server per process)
    if _unavailable is not None or "forkserver" not in mp.get_all_start_methods():
        return
    from multiprocessing import forkserver

    node_context()
    os.environ[_PARENT_ENV] = str(os.getpid())
    try:
        forkserver.ensure_running()
    except OSError as err:
        _unavailable = str(err)
        log.info("capture nodes are spawned, each loading its own modules: no fork server (%s)", err)
    finally:
        os.environ.pop(_PARENT_ENV, None)


def _preload() -> None:
    """In the server, before the rest of `_PRELOAD`: the kernels when they are cached (compiling is left to each
    node's own background thread: a thread here would be forked with it)."""
    # systemd and Ctrl-C signal the whole process group; the server ends when the main process does (its
    # alive pipe closes), so a restart of a node during shutdown still finds it.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import scipy.special  # noqa: F401  (the mock's blob stamps)

    from mvcap import kernels

    if kernels.is_cached():
        kernels.warm_up(capture_only=True)  # a node detects and fuses nothing


if os.environ.get(_PARENT_ENV) == str(os.getppid()):
    try:
        _preload()
    except Exception as err:  # a preload failure must not kill the server: each node then loads its own
        log.warning("capture-node server preload failed (%s: %s)", type(err).__name__, err)
