"""pymavlink's ``common`` dialect in MAVLink 2 (``MAVLINK20=1`` before pymavlink is imported):
the one import of it in the project."""

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

__all__ = ["mavlink"]
