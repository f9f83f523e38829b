"""The research bench: probes and ablations of the product's method, using only its public API (README.md)."""
