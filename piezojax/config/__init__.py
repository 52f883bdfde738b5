"""TOML configuration: parsing, key checking and defaults, into pytrees of parameters and
scenarios. Errors are ConfigError with one line saying what is wrong and how to fix it."""
