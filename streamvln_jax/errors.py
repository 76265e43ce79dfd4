"""Errors that reach the user as one line (no traceback) from the `streamvln-jax` command."""


class UserError(Exception):
    """Bad input from the user (a file, key or field); the message says what to fix."""
