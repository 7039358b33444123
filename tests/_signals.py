"""Children that take Ctrl-C as a terminal's foreground job does.

A suite started as a background job (``make test &``, nohup) ignores SIGINT, and its children inherit that, so a
test's SIGINT would then reach a child that ignores it. `sigint_default` (a `subprocess.Popen` preexec_fn) gives
the child SIGINT's default action back; Python then turns it into KeyboardInterrupt as in a terminal.
"""

from __future__ import annotations

import signal


def sigint_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
