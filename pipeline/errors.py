"""Errors that mean "the user gave bad input": the CLI prints one line and exits 2."""


class FdInputError(Exception):
    """Bad input from the user (paths, versions, tables, options). Nothing is written."""
