"""The `dream` command, one module per command group (`dream --help` lists them)."""
