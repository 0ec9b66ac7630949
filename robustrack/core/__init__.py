"""Array namespace, batch primitives, seeds and signals: what every layer uses, importing no other."""
