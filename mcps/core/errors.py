"""The project's one exception root: every error the project raises on purpose derives from it, so the
command line catches `McpsError` alone and prints its message (each class builds its own)."""
from __future__ import annotations


class McpsError(Exception):
    """An error of anesthesia-mcps, with a message meant for the person who caused it."""
