"""Warp's start-up, quiet unless asked.

Warp prints a banner at ``wp.init()`` and a line per module load, and its native library
writes a warning to the C stderr when no CUDA driver is found (every CPU-only machine).
A command's output should be its own, so :func:`init_warp` starts Warp with its logging
at warnings and holds the C stderr while the driver is probed; ``verbose`` shows all of
it. Warp 1.10 reads ``config.quiet``, later versions ``config.log_level``: both are set.
"""

from __future__ import annotations

import os
import sys
import tempfile

__all__ = ["init_warp", "quiet_warp"]


def quiet_warp(verbose: bool = False) -> None:
    """Set Warp's logging: everything with ``verbose``, else warnings and errors only."""
    import warp as wp

    wp.config.quiet = not verbose
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING


def init_warp(verbose: bool = False) -> None:
    """Initialise Warp (once per process) with :func:`quiet_warp`'s logging.

    Without ``verbose`` the native library's start-up text on file descriptor 2 is kept
    back and shown only if the initialisation fails.
    """
    import warp as wp

    quiet_warp(verbose)
    if verbose or _initialized(wp):
        wp.init()
        return
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:          # no file descriptor 2 (an embedded interpreter)
        wp.init()
        return
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            wp.init()
        except BaseException:
            os.dup2(saved, 2)
            held.seek(0)
            sys.stderr.write(held.read().decode(errors="replace"))
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _initialized(wp) -> bool:
    runtime = getattr(getattr(wp, "_src", None), "context", None)
    runtime = getattr(runtime, "runtime", None)
    return runtime is not None
