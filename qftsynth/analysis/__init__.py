"""Closed loops, the certificate (dense check, box search), simulation."""
