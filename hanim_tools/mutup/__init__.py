"""MUTUP, multicasting using TCP and UDP: the thesis's server-to-many-clients transport.

``protocol`` (the control link), ``datagrams`` (the UDP datagrams) and ``hub`` (the
server's data path) are sans-I/O; ``server`` and ``client`` are their asyncio layers.
"""
