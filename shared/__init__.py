"""Common code of the ivm services: configuration, key expressions, wire schemas, Zenoh plumbing."""
