"""Sweeps, worst case, sensitivity and the paper's reproduction."""
