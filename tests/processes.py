"""Helpers for tests that start and signal child processes."""

import signal


def default_sigint() -> None:
    """``preexec_fn`` of a child that is to be interrupted: SIGINT's default action. A job
    started in the background by a shell without job control (``nohup make test &``) ignores
    SIGINT, its children inherit that, and Python then installs no KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
