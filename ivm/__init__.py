"""ivm: visual memorability for robotic interestingness."""
