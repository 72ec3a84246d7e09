"""Logs: PX4 ULog and tlog, the CSV recording, the service's input log, and format detection
(:mod:`.detect`, :mod:`.sources`)."""
