"""Pure helpers under every other package: crash-safe file writes, config settings."""
