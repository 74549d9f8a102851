"""Command-line tools (console scripts) that tie the cores, adapters and bags together."""
