"""The ground floor's helpers: asyncio, clock text, progress, host facts (standard
library only; every floor may import them)."""
