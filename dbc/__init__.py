"""The CAN database of the suspension controller: ``suspension.dbc`` is the single source of
truth for every frame and signal; this package only makes it installable and locatable."""
from importlib import resources
from pathlib import Path

DBC_FILE = "suspension.dbc"


def dbc_path() -> Path:
    return Path(str(resources.files(__name__).joinpath(DBC_FILE)))
