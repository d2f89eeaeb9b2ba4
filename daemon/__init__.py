"""The slopemap daemon: configuration, recording, supervision and the command line."""
