"""whyte: warped-hypertime models of human presence for service robots."""

__version__ = "0.1.0"
