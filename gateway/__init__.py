"""cellsync gateway: the asyncio daemon, planning, execution, journal, API and ops CLI."""
