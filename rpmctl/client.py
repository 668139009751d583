"""Talking to a running daemon over its control socket (see rpmctl.daemon)."""

from __future__ import annotations

import os
from typing import Optional

DEFAULT_SOCKET = os.environ.get("RPMCTL_SOCKET", "/run/rpmctl/control.sock")


def try_daemon(args, request: dict) -> Optional[int]:
    """Hand the job to a daemon if one listens; None when there is none (run standalone)."""
    path = getattr(args, "socket", None) or DEFAULT_SOCKET
    if not os.path.exists(path):
        return None
    return None
