"""Inverse problems: fit scattering coefficients to target images with Optimistix."""
