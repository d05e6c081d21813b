"""Common code of the ivm services: configuration, wire schemas, key expressions."""
