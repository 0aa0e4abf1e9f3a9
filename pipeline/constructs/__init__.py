"""Value types (dataclasses) shared between stages."""
