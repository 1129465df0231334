"""Many flights at once: ``companion batch`` on dask.distributed (engine), one flight's import, replay,
review and summary (flight), and the fleet table and its page (table)."""
