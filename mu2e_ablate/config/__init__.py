"""Configuration: one typed schema per config-group option, composition, one-line errors."""
