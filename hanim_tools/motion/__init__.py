"""How a body moves: clips (``clip``), the body's pose solving and resets (``body``), and one
exporter per format (``export``)."""
