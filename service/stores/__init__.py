"""The parts of :class:`service.store.Store`, one module per resource over the one schema."""
