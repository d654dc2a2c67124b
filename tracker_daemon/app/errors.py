"""The one CLI error convention: a problem the user can fix is raised as :class:`UserError`
(or is an ``OSError`` or ``ValueError`` naming its file, line, device or field), and
``tracker_daemon.app.cli.main`` prints it as one line, without a traceback, and exits 2."""
from __future__ import annotations

import re

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # Ctrl+C, as a shell reports it


class UserError(Exception):
    """An error the user can fix; printed as one line, without a traceback."""


def first_line(e: BaseException) -> str:
    """An exception's first line, without terminal colours, or its type's name when it says nothing
    (torch and onnxruntime write pages of advice under the line that matters)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip()
    return (text.splitlines() or [type(e).__name__])[0]
