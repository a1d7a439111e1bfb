"""MUTUP, multicasting using TCP and UDP: the thesis's server-to-many-clients transport.

Sans-I/O: ``core`` (every decision of the server: the time and what arrived in, ``actions`` out) with
what it owns, ``links`` (the clients' links), ``performer`` (a performer's suit, hub and body), ``hub``
(a suit's samples by instant), ``resets``, ``limits`` (the rates and allowed sources) and ``config``;
``protocol`` (the control link's state machines, with ``framing`` and ``events``) and ``datagrams``
(the UDP datagrams); ``offline`` (the core run without sockets). Asyncio and sockets: ``server`` (the
core's shell), ``sources`` (what feeds it), ``fanout`` (frames to many addresses), ``dataplane`` (who sends them: a thread, or a process of its own), ``udp`` (sockets and
their bounded drain) and ``client`` (a client, and the protocol every client of frames keeps).
"""
