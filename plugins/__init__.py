"""Built-in plugins, one folder per kind. Each registers through the saypick.plugins entry point."""
