"""The onboard service (`companion run`): the asyncio shell around the Pipeline and the
response stage, and the parts it owns (status payloads, the flight recorder, logs, systemd)."""
