"""Errors that reach the user as one line, never as a traceback.

Anything the user can get wrong (a profile, a flag, a file) raises a subclass of
``UserError``; the CLI prints its message and exits non-zero. Bugs stay ordinary
exceptions so that they do show a traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: the message says what, where and what is allowed."""

    exit_code = 2


class ProfileError(UserError):
    """A link profile or scenario file failed validation."""

    def __init__(self, source: str, key_path: str, message: str) -> None:
        self.source = source
        self.key_path = key_path
        self.detail = message
        where = f"{source}: {key_path}" if key_path else source
        super().__init__(f"{where}: {message}")
