"""Input edges: where frames and sentences come from (bus, serial port, log files)."""
