"""Errors that are the user's to fix: the CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """Bad input or options (missing folder, unwritable output, wrong conf...)."""
