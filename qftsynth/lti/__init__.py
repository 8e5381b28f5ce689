"""Batched numerics of LTI systems: ZPK, polynomials, step responses, Nyquist."""
