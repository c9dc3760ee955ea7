"""Adapters to other control libraries (optional extras)."""
