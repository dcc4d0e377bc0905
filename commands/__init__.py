"""The bodies of the ``freecloth`` commands; ``cli.py`` (the typer app) parses options and calls these."""
