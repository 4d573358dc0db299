"""Typed parameters of every algorithm (torch-free: the API publishes these schemas)."""
