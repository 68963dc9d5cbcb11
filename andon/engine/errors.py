"""Errors raised for bad input: each names what was wrong and where."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input that the user can fix.

    `where` names the place (a file and line, a JSON path, a field); the message says what
    was expected and what came.
    """

    def __init__(self, message: str, where: str | None = None) -> None:
        self.where = where
        self.message = message
        super().__init__(f"{where}: {message}" if where else message)
