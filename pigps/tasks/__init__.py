"""Task specifications as plain data, and the pure-numpy point mass."""
