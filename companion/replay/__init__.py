"""``companion replay``: PX4 logs, tlogs and the project's own recordings through the live
detector, with the flight report (docs/replay.md)."""
