"""The YAML configurations saypick ships; read them with orchestrator.config."""
