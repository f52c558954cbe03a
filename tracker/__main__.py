"""`python -m tracker` is the `tracker` command."""

from .cli import main

raise SystemExit(main())
