"""ivm services: encoder, memory and scorer, each a pure core plus a thin Zenoh wrapper."""
