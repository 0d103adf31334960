"""Output edges: where events go (stdout, the alert socket, files, NMEA out)."""
