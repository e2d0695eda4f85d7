"""Linear algebra of the sparse normal equations: factorisations and their records."""
