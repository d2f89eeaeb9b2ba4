"""The lowest layer: errors, frames and rotations, stillness, EXIF and the flight-record format.

Everything here is shared by the drivers, the pipeline and the daemon, and imports nothing else
from slopemap.
"""
