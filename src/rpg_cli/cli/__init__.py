"""The `rpg` command line: thin typer functions, no algorithm code (STYLE: nerfstudio)."""
