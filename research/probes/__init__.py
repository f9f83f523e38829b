"""One script per question (research/README.md); run each as ``python -m research.probes.NAME``."""
