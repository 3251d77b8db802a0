"""saypick\x27s engine: state machine, plugin manager, configuration, event bus and CLI."""
