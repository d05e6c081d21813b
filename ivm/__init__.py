"""ivm: visual memorability for robotic interestingness."""

import sys

# ivm as a process: -P keeps the working directory off sys.path, so a file there (a click.py) cannot replace an import
COMMAND = [sys.executable, "-P", "-m", "ivm"]
