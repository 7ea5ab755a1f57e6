"""Interoperability with the authors' PyTorch reference: weight conversion and parity checks."""
