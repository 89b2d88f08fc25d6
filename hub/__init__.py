"""The hub: durable history, single-map BLS and cooperative-mapping merges."""
