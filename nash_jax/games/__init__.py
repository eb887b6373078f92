"""Concrete games."""
