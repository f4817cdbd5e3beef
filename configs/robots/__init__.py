"""Shipped robot configs and URDFs."""
