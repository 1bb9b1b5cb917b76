"""The compiled CPU forms of the networks' ops, in one place.

`check` decides whether a tensor takes them (the one test every op asks), `search` and
`layers` are the Numba loops (nearest-neighbour search; layer forwards and backwards),
and `ops` wraps the layer loops in torch autograd functions beside the plain-torch
reference each one is tested against.
"""
