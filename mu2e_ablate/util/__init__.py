"""Plumbing shared by every stage: atomic writes, progress reporting, provenance and hashes."""
