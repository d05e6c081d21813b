"""Foxglove: ivm's results as Foxglove channels, live over WebSocket and recorded as MCAP."""
