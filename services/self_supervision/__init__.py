"""Self-supervision service: the Mission Graph of dense features and projected foothold labels."""
