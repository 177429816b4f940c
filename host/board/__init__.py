"""The board side of the host: the serial link, telemetry, capture, settling, motion, the
shared port (serve, dashboard), port discovery and flashing."""
