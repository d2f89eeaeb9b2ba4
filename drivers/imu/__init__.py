"""The construction machine's IMU: protocol parsers, the serial reader and attitude estimation."""
