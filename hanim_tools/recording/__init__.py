"""Recordings of live sessions in MCAP: writing and reading them (``mcap_io``)."""
