"""Shipped robot and cell files (data package; see configs/ in the repo)."""
