"""Logs: PX4 ULog and tlog (with the output mapping both share, :mod:`.px4_outputs`), the CSV
recording (:mod:`.recording`, :mod:`.recording_writer`), the service's input log, and format
detection (:mod:`.detect`, :mod:`.sources`)."""
