"""The UAV over MAVLink: connection, telemetry decoding, camera capture events, MAVLink FTP."""
