"""MUTUP, multicasting using TCP and UDP: the thesis's server-to-many-clients transport.

``protocol`` is the sans-I/O core; ``server`` and ``client`` are its asyncio layers.
"""
