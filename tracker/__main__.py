"""`python -m tracker` is the `tracker` command."""

from .cli import entry

entry()
