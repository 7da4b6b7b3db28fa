"""The configuration error every layer raises and catches (its own module: no import cycle)."""


class ConfigError(ValueError):
    """A parameter outside its allowed range, or a config file that cannot be read."""
