"""Building blocks of the dynamic-surface controllers, one per module, in the paper's derivation order."""
