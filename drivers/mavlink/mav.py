"""pymavlink, imported once, speaking MAVLink 2 with the ardupilotmega dialect.

pymavlink chooses the wire version from the MAVLINK20 environment variable at import time, and the
camera messages we need (CAMERA_IMAGE_CAPTURED is id 263) exist only in MAVLink 2, so the variable
must be set before the first import anywhere in the process. Import pymavlink only through here.
The ardupilotmega dialect includes common.xml and also decodes ArduPilot's own messages in tlogs.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

__all__ = ["mavutil", "mavlink"]
