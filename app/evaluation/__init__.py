"""Scoring the engine on labelled queries: ``simplace evaluate``, its conditions (synthetic, seeded) and figures."""
