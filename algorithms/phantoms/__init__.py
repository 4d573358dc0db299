"""Seeded synthetic objects with known truth, and exact line integrals where they exist."""
