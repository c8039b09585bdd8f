"""The package version (one place: `drnwm --version`, provenance records, model cards)."""

__version__ = "0.1.0"
