"""Errors that are the user's to fix: the CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """Bad input or options (missing folder, unwritable output, wrong conf...)."""


class NotBuildable(Exception):
    """The model does not allow an output (e.g. no photo looks at the ground of a broken
    model): logged as one line, the other outputs go on."""
