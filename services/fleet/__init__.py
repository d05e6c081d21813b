"""A fleet: robots that send their base station only what is interesting (see deploy/fleet/)."""
