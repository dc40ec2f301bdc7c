"""The master console's Qt-free core: wire protocol, link, models, commands and the CLI."""

__version__ = "0.1.0"
