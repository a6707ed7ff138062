"""`python -m services.cli`: the same as the `dream` command."""

from services.cli.main import main

main()
