"""Shipped artifacts of the feedback channels (the manipulability field); a package so wheels carry them."""
