"""The ground floor's helpers: asyncio, clock text, progress, host facts, the subcommand
dispatcher (the standard library and ``companion.errors`` only; every floor may import them)."""
