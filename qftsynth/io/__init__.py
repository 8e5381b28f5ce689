"""Spec files, reports, figures, exports."""
