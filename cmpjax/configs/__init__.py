"""The experiment presets (YAML), shipped as package data; read with ``cmpjax.harness.presets``."""
