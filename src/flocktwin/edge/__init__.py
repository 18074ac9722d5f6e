"""Layer 2, the edge: sync protocol core, data reduction, durable outbox."""
