"""Figures: one module per job. matplotlib is imported only here."""
