"""The master console's Qt-free core: wire protocol, link, models, commands and the CLI."""

__version__ = "0.1.0"

# The default ports of the outlets, here so that the command line names them without importing them.
IGTL_PORT = 18944  # --igtl: OpenIGTLink's registered port, 3D Slicer's default
FOXGLOVE_PORT = 8765  # --foxglove: Foxglove's default for a WebSocket connection
