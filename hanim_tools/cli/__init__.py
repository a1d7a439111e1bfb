"""The console scripts: one module per command, shared option groups in :mod:`.common`.

Each command module has ``parser()`` and ``main(argv=None) -> int``; user
errors exit with status 2 and one line on stderr. The modules hold argument
handling only: the work is in the library modules they call.
"""
