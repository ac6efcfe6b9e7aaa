"""Transports of the magsphere service: payload formats (``wire``) and the buses that carry them."""
